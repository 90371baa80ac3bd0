"""The models a vehicle runs: one encoder factory (``make_encoder``) and one fusion dispatcher (``Fusion``).

Encoders: `oracle` fits Gaussians to the CAV's own semantic LiDAR points: an upper bound on what a
camera encoder can send, and not vision-only. `learned` runs the shipped VOGS-CP vision encoder on
the CAV's four camera images. Fusion: `single`, `zero-shot` (stacking) or `learned` (the shipped
cross-agent fusion module).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from vogs_cp.agents.checkpoints import (
    CheckpointError,
    encoder_from_checkpoint,
    fusion_from_checkpoint,
    read_checkpoint,
    splat_radius,
)
from vogs_cp.errors import VogsCpError
from vogs_cp_core import Gaussians, VoxelGrid
from vogs_cp_core.encoder import ImageFeatures
from vogs_cp_core.fusion import CrossAgentFusion
from vogs_cp_core.oracle import EMPTY_WEIGHT_BY_CELL, fit_gaussians_adaptive

ORACLE_GAUSSIANS = 25_600  # the oracle's default budget per frame: the paper's setting


class EncoderError(VogsCpError):
    """The encoder asked for cannot run (for example no trained checkpoint)."""


@dataclass(frozen=True)
class EncodedFrame:
    gaussians: Gaussians  # in the CAV's LiDAR frame
    empty_weight: float  # the weight of the empty Gaussian the ego splats with
    vision_only: bool
    radius_sigmas: float = 3.0  # the splat truncation the encoder was trained with


class OracleEncoder:
    name = "oracle"
    staged = False  # one step: encode
    vision_only = False  # fitted to the CAV's semantic LiDAR: an upper bound on what cameras can give
    needs_images = False
    image_size = None  # images (for the viewer only) at the dataset's size

    def __init__(self, scenario, *, grid: VoxelGrid, max_gaussians: int | None = None) -> None:
        self.scenario = scenario
        self.grid = grid
        self.max_gaussians = ORACLE_GAUSSIANS if max_gaussians is None else max_gaussians
        self._cell: float | None = None  # the cell of the previous frame, tried first

    def warm_up(self) -> None:
        """Load the compiled fit kernels now (about a second), not inside the first frame."""
        # The dtypes of encode's arrays (float32 points, uint8 labels): numba compiles one version per dtype.
        points = torch.tensor([[0.1, 0.1, 0.1], [0.2, 0.3, 0.1], [0.3, 0.2, 0.15]], dtype=torch.float32)
        fit_gaussians_adaptive(points, torch.tensor([5, 5, 5], dtype=torch.uint8), range_min=self.grid.range_min,
                               range_max=self.grid.range_max, max_gaussians=self.max_gaussians)

    def encode(self, frame) -> EncodedFrame:
        from vogs_cp.scenarios import load_semantic_points

        xyz, labels = load_semantic_points(self.scenario, frame.cav_id, frame.timestamp)
        g, cell = fit_gaussians_adaptive(
            torch.from_numpy(xyz),
            torch.from_numpy(labels),  # uint8
            range_min=self.grid.range_min,
            range_max=self.grid.range_max,
            max_gaussians=self.max_gaussians,
            voxel_size=min(self.grid.voxel_size),
            start_cell=self._cell,
        )
        self._cell = cell
        # The empty weight makes a voxel occupied where its Gaussians' summed density passes about
        # 0.2-0.45 (the empty Gaussian's own density is about 0.9 inside the grid).
        return EncodedFrame(g, EMPTY_WEIGHT_BY_CELL[cell], vision_only=self.vision_only)


class LearnedEncoder:
    name = "learned"
    vision_only = True
    needs_images = True

    def __init__(self, *, checkpoint: str | None = None, device: str = "cpu", max_gaussians: int | None = None) -> None:
        """max_gaussians: keep the N most opaque of the checkpoint's Gaussians (None: all of them)."""
        try:
            ckpt = read_checkpoint(checkpoint)
            self.model = encoder_from_checkpoint(ckpt)
        except CheckpointError as exc:
            raise EncoderError(f"--encoder learned needs a trained checkpoint: {exc}") from None
        anchors = self.model.cfg.num_gaussians
        if max_gaussians is not None and max_gaussians > anchors:
            raise EncoderError(f"--max-gaussians {max_gaussians}: the learned encoder of the checkpoint makes "
                               f"{anchors} Gaussians per frame; give at most {anchors} (the most opaque are kept)")
        self.max_gaussians = max_gaussians
        self.model.eval().to(device)
        self.device = device
        self.empty_weight = float(self.model.empty_weight.detach())
        self.radius_sigmas = splat_radius(ckpt)
        self.image_size = tuple(ckpt["encoder_config"]["image_size"])  # (W, H) the encoder was trained at

    def warm_up(self) -> None:
        """Compile (or load from numba's cache) the encoder's CPU inference kernel and run it once on a blank
        frame now, not in the first frame."""
        self.model.warm_up(full=True)

    @property
    def staged(self) -> bool:
        """Whether a caller may encode in two steps, ``features`` then ``finish`` of the anchors it needs
        (a sender: those that can reach a receiver's ROI). Not with max_gaussians, which keeps the most
        opaque of the whole set."""
        return self.max_gaussians is None

    def anchors(self) -> tuple[torch.Tensor, float]:
        """(the anchors' means [P, 3] in the LiDAR frame, how far per axis a Gaussian ends up from its
        anchor at most): what ``vogs_cp_core.reaching_roi`` needs."""
        return self.model.anchor_positions().cpu(), self.model.reach_m

    @torch.no_grad()
    def features(self, frame) -> ImageFeatures:
        """The first step: the frame's image features (the backbone), needing nothing of the receivers."""
        import numpy as np

        images = np.stack([cam.image for cam in frame.cameras])  # [4, H, W, 3] uint8
        images = torch.from_numpy(images).permute(0, 3, 1, 2).float().div(255.0)[None]  # [1, 4, 3, H, W]
        l2i = torch.stack([torch.as_tensor(cam.lidar_to_image, dtype=torch.float32) for cam in frame.cameras])
        return self.model.image_features(images.to(self.device), l2i[None].to(self.device))

    @torch.no_grad()
    def finish(self, features: ImageFeatures, select: torch.Tensor | None = None) -> EncodedFrame:
        """The second step: the Gaussians of the selected anchors (a bool mask [P]; None: all)."""
        g = self.model.gaussians_from(features, select=select)[0].detach().to("cpu")
        if self.max_gaussians is not None and self.max_gaussians < len(g):
            keep = torch.topk(g.opacities, self.max_gaussians, sorted=False).indices.sort().values
            g = g[keep]
        return EncodedFrame(g, self.empty_weight, vision_only=self.vision_only, radius_sigmas=self.radius_sigmas)

    def encode(self, frame) -> EncodedFrame:
        return self.finish(self.features(frame))


def make_encoder(name: str, scenario, *, grid: VoxelGrid, max_gaussians: int | None = None, device: str = "cpu",
                 checkpoint: str | None = None):
    """checkpoint: the learned encoder's file (None: the shipped one)."""
    if name == "oracle":
        return OracleEncoder(scenario, grid=grid, max_gaussians=max_gaussians)
    if name == "learned":
        return LearnedEncoder(checkpoint=checkpoint, device=device, max_gaussians=max_gaussians)
    raise EncoderError(f"--encoder: unknown encoder {name!r} (oracle, learned)")


@dataclass(frozen=True)
class Fused:
    """The ego's fused set and how it differs from the ego's own [N]: rows [0, N) are the own Gaussians,
    those of ``changed`` ([N] bool, None: none) moved or re-weighted by the fusion; rows from N on were
    added (stacked or unmatched received ones). The additive splat of the fused set is then the own
    set's plus that of ``added()`` minus that of ``replaced()`` (``EgoFrameCloser._labels``)."""

    gaussians: Gaussians
    own: Gaussians
    changed: torch.Tensor | None = None

    def added(self) -> Gaussians:
        """The fused rows that are not own Gaussians as they were: the changed ones and the appended ones."""
        n = len(self.own)
        if self.changed is None or not bool(self.changed.any()):
            return self.gaussians[n:]
        keep = torch.cat((self.changed, torch.ones(len(self.gaussians) - n, dtype=torch.bool)))
        return self.gaussians[keep]

    def replaced(self) -> Gaussians | None:
        """The own Gaussians the fused set holds changed, as they were (None: none)."""
        if self.changed is None or not bool(self.changed.any()):
            return None
        return self.own[self.changed]


@dataclass
class Fusion:
    """The ego's fusion: its own Gaussians and the received sets (in the ego frame) -> one set."""

    variant: str  # "single", "zero-shot" or "learned"
    module: CrossAgentFusion | None = None  # the learned variant's

    def warm_up(self) -> None:
        """Compile the learned module's neighbour search now, not in the first frame."""
        if self.module is not None:
            self.module.warm_up()

    def __call__(self, own: Gaussians, received: list[Gaussians]) -> Fused:
        """The fused set, on own's device (the module runs where it was placed, ``make_fusion``)."""
        if self.variant == "single" or not received:
            return Fused(own, own)
        if self.module is None:  # stacking: one copy of every set into one, on own's device
            return Fused(Gaussians.cat([own, *(g.to(own.device, own.dtype) for g in received)]), own)
        device = next(self.module.parameters()).device
        with torch.no_grad():
            out = self.module.fuse(own.to(device), Gaussians.cat([g.to(device, own.dtype) for g in received]))
        return Fused(out.gaussians.to(own.device), own, out.changed.to(own.device))


FUSIONS = ("single", "zero-shot", "learned")


def make_fusion(variant: str, *, device: str = "cpu", checkpoint: str | None = None) -> Fusion:
    """checkpoint: the learned module's file (None: the shipped one)."""
    if variant not in FUSIONS:
        raise VogsCpError(f"--fusion: unknown mode {variant!r} ({', '.join(FUSIONS)})")
    if variant != "learned":
        return Fusion(variant)
    try:
        return Fusion(variant, fusion_from_checkpoint(read_checkpoint(checkpoint)).to(device).eval())
    except CheckpointError as exc:
        raise VogsCpError(f"--fusion learned needs a trained checkpoint: {exc}") from None
