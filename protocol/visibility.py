"""What a receiver can see for itself, as its sender estimates it: the ``lacks``, ``lacks-rare`` and
``lacks-rare-size`` scores.

Selection runs on Gaussians already moved into the receiver's LiDAR frame, so the receiver sits
at the origin and its cameras are the dataset's mounting (the same on every CAV: front,
right-rear, left-rear, back). ``ReceiverView`` holds those cameras (``camera_view`` builds it
from a dataset frame's cameras) and three parameters. For a Gaussian with mean m, opacity a and
class scores c:

- ``in_view``: m projects inside the image of at least one camera, at a depth of at least
  ``near_m`` (closer than that is the receiver's own body, or too close to be of use).
- ``transmittance`` T (with ``occlusion``, off by default; else 1): how much of m the receiver's
  camera sees past the sender's own Gaussians, the only scene the sender knows. In the camera that sees m (the first in mounting order), the
  image is cut into BINS_X x BINS_Y bins; every Gaussian j in view covers the bins whose centres lie
  within its projected middle scale f s_mid / depth (at least its own bin, at most
  MAX_FOOTPRINT_BINS), and a Gaussian more than ``occluder_gap_m`` nearer than m that covers m's
  bin lets 1 - a_j of it through: T = prod (1 - a_j). The gap keeps a surface from hiding itself.
- ``resolution``: 1 / (1 + (|m| / range_m)^2), how well cameras resolve m at its distance (1/2
  at ``range_m``).

seen = in_view x T x resolution, lacks = 1 - seen, and the ``lacks`` ranking sends Gaussians by
lacks x confidence (confidence = a x max c, the ``confidence`` policy's score), descending, ties by
confidence then index: what the receiver cannot see well itself first, the most confident of
those first, and a Gaussian it sees perfectly only after every other.

The ``lacks-rare`` ranking multiplies that score by the Gaussian's class rarity in the set being
sent: with p_i its class scores normalised to sum to 1 and share_c = mean_i p_ic the set's share of
class c, rarity_i = sum_c p_ic / share_c (a Gaussian of a class that fills a tenth of the set weighs
ten). mIoU averages classes, so under a byte budget a vehicle or a pole buys more of it than one more
road Gaussian. It resolves at ``RARE_RANGE_M`` instead of the view's ``range_m``: the exponent 1 and
the 10 m were chosen on the training split of Table 1 (``bench/selection.py --variants``,
docs/results/budget/selection_study), and the test split's budget sweep confirms them.

The ``lacks-rare-size`` ranking (the default) multiplies lacks-rare's score by (s_x s_y s_z)^SIZE_POWER,
the sixth root of the Gaussian's volume. Every Gaussian costs the same bytes on the wire, and a larger
one covers more voxels, but what it buys of the mIoU grows much slower than its volume: the power
1/6 was chosen on the train and validate splits with the shipped checkpoint (``bench/selection.py
--variants``, docs/results/budget/selection_study_2c06c3b5), 1/4 and 1/3 kept as much on validate and
less on train, 1/2 less on both.

The transmittance is a numba kernel (one pass in depth order, each Gaussian painting its
footprint once); ``transmittance_reference`` is the same quantity by brute force over all pairs,
the tests' oracle.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numba
import numpy as np
import torch
from torch import Tensor

from vogs_cp_core import Gaussians

BINS_X, BINS_Y = 64, 48  # occlusion bins per camera image (about 1.6 degrees each on the dataset's cameras)
MAX_FOOTPRINT_BINS = 12.0  # radius cap of one Gaussian's footprint, in bins
RARE_RANGE_M = 10.0  # the lacks-rare ranking's resolution range (the module docstring says why)
SIZE_POWER = 1.0 / 6.0  # lacks-rare-size: the power of the Gaussian's volume its score is multiplied by


class Camera(Protocol):
    """What ``camera_view`` reads of a camera (``vogs_cp.scenarios.CameraFrame`` has it)."""

    lidar_to_image: Tensor  # [4, 4]: [u d, v d, d, 1] = M @ [x, y, z, 1] in the CAV's LiDAR frame
    image_size: tuple[int, int]  # (width, height) of the image M maps to


@dataclass(frozen=True)
class ReceiverView:
    """The receiver's cameras in its own LiDAR frame, and how the ``lacks`` score weighs them."""

    lidar_to_image: Tensor  # [C, 4, 4] float64
    image_size: Tensor  # [C, 2] float64, (width, height)
    range_m: float = 20.0  # distance at which the receiver resolves a Gaussian half as well (lacks-rare: RARE_RANGE_M)
    near_m: float = 1.0  # nearer than this to a camera counts as not seen, and hides nothing
    occluder_gap_m: float = 0.5  # a Gaussian hides only what lies this much farther along its ray
    # Off by default: the learned encoder's Gaussians fill space with low-opacity clouds, so nearly
    # every Gaussian sits behind others and the term ranks little better than confidence; frusta and
    # distance alone kept more of the collaborative gain at a quarter of the volume on the default
    # scenario. On, it is there for sweeps (and for encoders whose Gaussians sit on surfaces).
    occlusion: bool = False

    def __post_init__(self) -> None:
        c = self.lidar_to_image.shape[0] if self.lidar_to_image.dim() == 3 else -1
        if self.lidar_to_image.shape != (c, 4, 4) or c < 1 or self.image_size.shape != (c, 2):
            raise ValueError(
                f"ReceiverView needs lidar_to_image [C, 4, 4] and image_size [C, 2] with C >= 1, got "
                f"{list(self.lidar_to_image.shape)} and {list(self.image_size.shape)}"
            )
        if not (self.range_m > 0 and self.near_m >= 0 and self.occluder_gap_m >= 0):
            raise ValueError(
                f"ReceiverView range_m must be > 0, near_m and occluder_gap_m >= 0, got {self.range_m}, "
                f"{self.near_m}, {self.occluder_gap_m}"
            )


def camera_view(cameras: Sequence[Camera], **parameters) -> ReceiverView:
    """The ReceiverView of a dataset frame's cameras (``load_frame(...).cameras``): their mounting,
    camera_to_lidar and intrinsic as the dataset composes them in lidar_to_image, is the same on
    every CAV, so any frame's cameras describe every receiver in its own frame. ``parameters``:
    range_m, near_m, occluder_gap_m, occlusion."""
    if len(cameras) == 0:
        raise ValueError("camera_view needs at least one camera")
    matrices = torch.stack([torch.as_tensor(cam.lidar_to_image, dtype=torch.float64) for cam in cameras])
    sizes = torch.tensor([[float(cam.image_size[0]), float(cam.image_size[1])] for cam in cameras],
                         dtype=torch.float64)  # fmt: skip
    return ReceiverView(matrices, sizes, **parameters)


def focal_px(lidar_to_image: Tensor) -> Tensor:
    """[C] the horizontal focal length in pixels of matrices [C, 4, 4] = K [R | t]: with rows a1, a3
    of K R, a3 is the unit optical axis and a1 = f r1 + c_x a3, so f = |a1 - (a1 . a3) a3|."""
    a1, a3 = lidar_to_image[:, 0, :3], lidar_to_image[:, 2, :3]
    a3n = a3 / a3.norm(dim=1, keepdim=True)
    return (a1 - (a1 * a3n).sum(dim=1, keepdim=True) * a3n).norm(dim=1) / a3.norm(dim=1)


@dataclass(frozen=True)
class Projection:
    """Where the receiver's cameras see each Gaussian (-1 / NaN where none does)."""

    camera: np.ndarray  # [P] int64, the first camera that sees the mean, -1 if none
    bin_xy: np.ndarray  # [P, 2] float64, the mean in that camera's bin coordinates
    depth_m: np.ndarray  # [P] float64, along that camera's axis
    footprint_bins: np.ndarray  # [P] float64, the radius the Gaussian covers, in bins


def project(gaussians: Gaussians, view: ReceiverView) -> Projection:
    """Each Gaussian's camera, bin position, depth and footprint (see the module docstring)."""
    g = gaussians.detach().to("cpu", torch.float64)
    n = len(g)
    means_h = torch.cat([g.means, torch.ones(n, 1, dtype=torch.float64)], dim=1)  # [P, 4]
    image = torch.einsum("cij,pj->cpi", view.lidar_to_image, means_h)  # [C, P, 4]
    depth = image[..., 2]  # [C, P]
    safe = torch.where(depth > 0, depth, torch.ones_like(depth))
    u, v = image[..., 0] / safe, image[..., 1] / safe
    w, h = view.image_size[:, 0:1], view.image_size[:, 1:2]
    inside = (depth >= max(view.near_m, 1e-9)) & (u >= 0) & (u < w) & (v >= 0) & (v < h)  # [C, P]
    any_inside = inside.any(dim=0)
    camera = torch.where(any_inside, inside.to(torch.int64).argmax(dim=0), torch.full((n,), -1))
    pick = camera.clamp(min=0)[None]
    cols = torch.arange(n)
    bx = (u / w * BINS_X)[pick[0], cols]
    by = (v / h * BINS_Y)[pick[0], cols]
    d = depth[pick[0], cols]
    focal = focal_px(view.lidar_to_image)  # [C]
    mid = g.scales.sort(dim=1).values[:, 1]  # [P]
    radius = focal[pick[0]] * mid / d.clamp(min=1e-9) / w[pick[0], 0] * BINS_X
    nan = torch.full((n,), math.nan, dtype=torch.float64)
    return Projection(
        camera=camera.numpy(),
        bin_xy=torch.stack([torch.where(any_inside, bx, nan), torch.where(any_inside, by, nan)], dim=1).numpy(),
        depth_m=torch.where(any_inside, d, nan).numpy(),
        footprint_bins=torch.where(any_inside, radius.clamp(max=MAX_FOOTPRINT_BINS), nan).numpy(),
    )


@numba.njit(cache=True, nogil=True)
def _nb_transmittance(order, camera, bin_xy, depth, radius, alpha, gap, n_cameras, out):
    # order [Q]: the Gaussians in view by increasing depth (stable); out [P] float64 (1 preset).
    # Front to back: every Gaussian farther than gap behind the occluders painted so far reads its
    # bin, then the occluders it has passed are painted in turn.
    buf = np.ones((n_cameras, BINS_Y, BINS_X))
    painted = 0
    q = order.shape[0]
    for t in range(q):
        i = order[t]
        while painted < q and depth[order[painted]] < depth[i] - gap:
            j = order[painted]
            painted += 1
            r = max(radius[j], 0.7072)  # covers its own bin at least
            x0, y0 = bin_xy[j, 0], bin_xy[j, 1]
            for by in range(max(int(math.floor(y0 - r)), 0), min(int(math.floor(y0 + r)) + 1, BINS_Y)):
                for bx in range(max(int(math.floor(x0 - r)), 0), min(int(math.floor(x0 + r)) + 1, BINS_X)):
                    if (bx + 0.5 - x0) ** 2 + (by + 0.5 - y0) ** 2 <= r * r:
                        buf[camera[j], by, bx] *= 1.0 - alpha[j]
        bx = min(max(int(math.floor(bin_xy[i, 0])), 0), BINS_X - 1)
        by = min(max(int(math.floor(bin_xy[i, 1])), 0), BINS_Y - 1)
        out[i] = buf[camera[i], by, bx]


def transmittance(gaussians: Gaussians, view: ReceiverView, projection: Projection | None = None) -> np.ndarray:
    """T [P] float64 in [0, 1]: how much of each Gaussian the receiver sees past the sender's others
    (1 where no camera sees it, or without ``view.occlusion``)."""
    p = project(gaussians, view) if projection is None else projection
    out = np.ones(len(p.camera))
    if not view.occlusion:
        return out
    in_view = np.flatnonzero(p.camera >= 0)
    order = in_view[np.argsort(p.depth_m[in_view], kind="stable")]
    alpha = gaussians.opacities.detach().to("cpu", torch.float64).numpy()
    _nb_transmittance(order, p.camera, p.bin_xy, p.depth_m, p.footprint_bins, alpha, float(view.occluder_gap_m),
                      int(view.lidar_to_image.shape[0]), out)  # fmt: skip
    return out


def transmittance_reference(gaussians: Gaussians, view: ReceiverView) -> np.ndarray:
    """``transmittance`` by brute force over all pairs (small sets only): the tests' oracle."""
    p = project(gaussians, view)
    alpha = gaussians.opacities.detach().to("cpu", torch.float64).numpy()
    out = np.ones(len(p.camera))
    for i in np.flatnonzero(p.camera >= 0):
        own_bin = np.clip(np.floor(p.bin_xy[i]), 0, (BINS_X - 1, BINS_Y - 1)) + 0.5
        for j in np.flatnonzero(p.camera == p.camera[i]):
            r = max(p.footprint_bins[j], 0.7072)
            near_enough = p.depth_m[j] < p.depth_m[i] - view.occluder_gap_m
            if near_enough and ((own_bin - p.bin_xy[j]) ** 2).sum() <= r * r:
                out[i] *= 1.0 - alpha[j]
    return out


def seen(gaussians: Gaussians, view: ReceiverView) -> Tensor:
    """[P] float64 in [0, 1]: in_view x transmittance x resolution, how well the receiver sees each
    Gaussian itself."""
    p = project(gaussians, view)
    in_view = torch.from_numpy(p.camera >= 0).double()
    t = torch.from_numpy(transmittance(gaussians, view, p))
    distance = gaussians.means.detach().to("cpu", torch.float64).norm(dim=1)
    return in_view * t / (1.0 + (distance / view.range_m) ** 2)


def class_rarity(gaussians: Gaussians) -> Tensor:
    """[P] float64: sum_c p_ic / share_c, how rare in this set the classes of each Gaussian are (see the
    module docstring); classes no Gaussian scores do not count."""
    p = gaussians.semantics.detach().to("cpu", torch.float64)
    if len(p) == 0:
        return torch.zeros(0, dtype=torch.float64)
    p = p / p.sum(dim=1, keepdim=True).clamp_min(1e-12)
    return p @ (1.0 / p.mean(dim=0).clamp_min(1e-12))  # a class no Gaussian scores has p = 0 throughout


def lacks_order(gaussians: Gaussians, view: ReceiverView, *, rare: bool = False, size: bool = False) -> Tensor:
    """All indices [P] int64 by (1 - seen) x confidence, descending; ties by confidence, then index.
    rare: the ``lacks-rare`` ranking, that score times ``class_rarity`` with seen at ``RARE_RANGE_M``;
    size (with rare): ``lacks-rare-size``, that times the volume s_x s_y s_z to the ``SIZE_POWER``."""
    if size and not rare:
        raise ValueError("lacks_order: size is a term of the lacks-rare ranking (rare=True)")
    g = gaussians.detach().to("cpu")
    if len(g) == 0:
        return torch.zeros(0, dtype=torch.int64)
    confidence = (g.opacities * g.semantics.max(dim=1).values).double().numpy()
    if rare:
        view = dataclasses.replace(view, range_m=RARE_RANGE_M)
    score = (1.0 - seen(g, view).numpy()) * confidence
    if rare:
        score = score * class_rarity(g).numpy()
    if size:
        score = score * g.scales.double().prod(dim=1).pow(SIZE_POWER).numpy()
    order = np.lexsort((np.arange(len(g)), -confidence, -score))
    return torch.from_numpy(order.astype(np.int64))
