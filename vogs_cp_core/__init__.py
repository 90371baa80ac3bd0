"""vogs_cp_core: pure math and models of VOGS-CP (torch in, torch out; no I/O, no Zenoh)."""

from vogs_cp_core.encoder import EncoderConfig, GaussianEncoder
from vogs_cp_core.fusion import CrossAgentFusion, fuse_variant
from vogs_cp_core.gaussians import (
    CLASS_NAMES,
    EMPTY_CHANNEL,
    EMPTY_LABEL,
    FLOATS_PER_GAUSSIAN,
    NUM_CLASSES,
    NUM_LABELS,
    Gaussians,
)
from vogs_cp_core.geometry import covariances, cull_to_roi, reaching_roi, transform_gaussians
from vogs_cp_core.grid import VoxelGrid
from vogs_cp_core.losses import (
    REFERENCE_CLASS_WEIGHTS,
    lovasz_softmax,
    occupancy_loss,
    weighted_cross_entropy,
)
from vogs_cp_core.metrics import OccupancyMetric
from vogs_cp_core.neighbors import radius_neighbors
from vogs_cp_core.rotations import (
    pose_to_matrix,
    q2r,
    quat_canonical,
    quat_conjugate,
    quat_multiply,
    quat_normalize,
    r2q,
    random_quaternions,
    relative_transform,
    rigid_inverse,
)
from vogs_cp_core.splatting import (
    EmptyGaussian,
    count_pairs,
    labels_of_sums,
    logits_to_labels,
    splat,
    splat_labels,
)

__all__ = [
    "CrossAgentFusion",
    "EncoderConfig",
    "GaussianEncoder",
    "fuse_variant",
    "radius_neighbors",
    "CLASS_NAMES",
    "EMPTY_CHANNEL",
    "EMPTY_LABEL",
    "FLOATS_PER_GAUSSIAN",
    "NUM_CLASSES",
    "NUM_LABELS",
    "REFERENCE_CLASS_WEIGHTS",
    "OccupancyMetric",
    "EmptyGaussian",
    "Gaussians",
    "VoxelGrid",
    "covariances",
    "cull_to_roi",
    "reaching_roi",
    "count_pairs",
    "labels_of_sums",
    "logits_to_labels",
    "lovasz_softmax",
    "occupancy_loss",
    "pose_to_matrix",
    "q2r",
    "quat_canonical",
    "quat_conjugate",
    "quat_multiply",
    "quat_normalize",
    "r2q",
    "random_quaternions",
    "relative_transform",
    "rigid_inverse",
    "splat",
    "splat_labels",
    "transform_gaussians",
    "weighted_cross_entropy",
]
