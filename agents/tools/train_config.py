"""The settings of a training run (``TrainConfig``) and its presets: no torch here, so that `vogs-cp train
--help`, whose flags are generated from these fields, answers without loading it."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import asdict, dataclass, field, replace

from vogs_cp.errors import VogsCpError

STAGES = ("single", "collab")
COLLAB_FUSIONS = ("learned", "naive")
POOLINGS = ("attention", "mean")  # vogs_cp_core.fusion.CrossAgentFusion's, here without loading torch
MATCHED = ("absorb", "keep")  # CrossAgentFusion(absorb_matched=True / False)
SINGLE_GTS = ("ego", "collab")  # --single-gt: the GT of the joint stage's loss on the ego's own Gaussians
FUSION_FIELDS = ("fusion_radius", "pooling", "matched")  # the learned fusion module's settings (collab, learned)


@dataclass(frozen=True)
class TrainConfig:
    """Every setting of a training run; `vogs-cp train`'s flags are generated from these fields
    (agents/cli/train.py), so each default is written here alone."""

    stage: str
    data: str
    out: str
    fusion: str = "learned"
    init: str | None = None
    steps: int = 1000
    epochs: float | None = None  # when set, steps = ceil(epochs * training frames / (batch * accum))
    lr: float = 1e-3
    weight_decay: float = 0.01
    warmup: int = 50
    clip: float = 35.0
    accum: int = 1
    batch: int = 1  # global: frames per micro-batch over all processes
    num_gaussians: int | None = None  # None: EncoderConfig's from scratch, the checkpoint's with --init
    image_size: tuple[int, int] | None = None  # None: EncoderConfig's (single stage from scratch)
    radius_sigmas: float = 3.0
    # --stage collab --fusion learned: the fusion's neighbourhood radius rho (m) and pooling rule; None keeps
    # the --init checkpoint's, or CrossAgentFusion's own default (0.4 m, attention) for a fusion trained anew
    fusion_radius: float | None = None
    pooling: str | None = None
    matched: str | None = None  # absorb or keep: the received Gaussians with an ego Gaussian within rho
    joint: bool = False  # collab, learned: train the encoder with the fusion module, end to end
    single_weight: float = 1.0  # --joint: weight of the ego's own loss (on --single-gt's GT) beside the fused one
    single_gt: str = "ego"  # --joint: the GT of that loss, the ego's own (ego) or the collaborative one (collab)
    budget_augment: float = 0.0  # collab, learned: probability that a frame's received sets are cut as a budget would
    max_frames: int | None = None
    val_split: str | None = "validate"
    val_every: int = 100
    val_frames: int | None = 32
    workers: int = 0
    amp: bool = True
    seed: int = 0
    device: str = "auto"
    checkpoint_every: int = 100
    time_limit_s: float | None = None
    stop_at: int | None = None
    encoder_overrides: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["image_size"] = None if self.image_size is None else list(self.image_size)
        return d


# The paper's configuration (Implementation Details): 25,600 Gaussians, AdamW lr 2e-4, weight decay 0.01,
# 500 warm-up iterations then cosine, batch 8, 30 epochs; images at OPV2V's native 800 x 600 (the paper
# resizes nothing it reports); GaussianFormer's 4 refinement blocks and 128-wide embedding; a ResNet-34-wide
# backbone (64 to 512 channels, FPN width 128) trained from scratch, nothing pretrained being downloadable.
PRESETS: dict[str, dict] = {
    "paper": {
        "num_gaussians": 25600, "lr": 2e-4, "weight_decay": 0.01, "warmup": 500, "batch": 8, "epochs": 30,
        "image_size": (800, 600),
        "encoder_overrides": {"num_blocks": 4, "embed_dim": 128, "feature_dim": 128,
                              "backbone_channels": (64, 128, 256, 512)},
    },
}
SCHEDULE_FIELDS = ("lr", "weight_decay", "warmup", "batch", "epochs")  # what a preset sets for a collab stage


def preset_config(cfg: TrainConfig, name: str, *, given: Iterable[str] = ()) -> TrainConfig:
    """cfg with preset ``name``'s values, except the fields in ``given`` (set by the user); a collab stage
    or a single stage from --init keeps its checkpoint's encoder and takes the schedule alone."""
    if name not in PRESETS:
        raise VogsCpError(f"--preset must be one of {', '.join(PRESETS)}, got {name!r}")
    values = dict(PRESETS[name])
    if cfg.stage == "collab" or cfg.init is not None:
        values = {k: v for k, v in values.items() if k in SCHEDULE_FIELDS}
    given = set(given)
    if "encoder_overrides" in values:
        values["encoder_overrides"] = {**values["encoder_overrides"], **cfg.encoder_overrides}
    return replace(cfg, **{k: v for k, v in values.items() if k not in given})
