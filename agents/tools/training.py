"""Training of the vision encoder (--stage single) and the cross-agent fusion (--stage collab).

Checkpoints are read and written through ``agents.checkpoints`` (format in its docstring). Beside
``<out>`` a run keeps ``<out>.state.pt`` (optimiser state, step and stream position for ``--resume``; not
shipped), ``<out>.log.jsonl`` (one line per step and per validation) and ``<out>.best.pt`` (the checkpoint
of the best validation mIoU so far).

Scale: frames stream from the split (``train_data``), ``batch`` is the global batch of one optimiser
step (all processes together; each of W takes batch / W per micro-batch, ``accum`` micro-batches a step),
bf16 autocast of the encoder on CUDA (``amp``), and ``torchrun --nproc-per-node N -m vogs_cp train``
runs N processes under DDP (rank and world size from the environment; NCCL on CUDA, gloo on the CPU):
rank 0 alone validates, logs and writes. A resumed run continues the stream at its global position on
any number of processes.
"""

from __future__ import annotations

import abc
import contextlib
import copy
import json
import logging
import math
import os
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from vogs_cp.agents.checkpoints import (
    CHECKPOINT_FORMAT,
    encoder_from_checkpoint,
    fusion_kwargs,
    load_checkpoint,
    resolve_device,
    save_checkpoint,
    splat_radius,
)
from vogs_cp.agents.tools.train_config import (
    COLLAB_FUSIONS,
    FUSION_FIELDS,
    POOLINGS,
    SINGLE_GTS,
    STAGES,
    TrainConfig,
)
from vogs_cp.agents.tools.train_data import (
    CavSample,
    EgoSample,
    FrameDataset,
    GlobalBatchSampler,
    batch_loader,
    cav_sample,
    has_split,
    in_order,
    split_index,
)
from vogs_cp.errors import VogsCpError
from vogs_cp_core import (
    Gaussians,
    VoxelGrid,
    cull_to_roi,
    logits_to_labels,
    relative_transform,
    transform_gaussians,
)
from vogs_cp_core.encoder import EncoderConfig, GaussianEncoder
from vogs_cp_core.fusion import CrossAgentFusion, fuse_variant
from vogs_cp_core.losses import occupancy_loss
from vogs_cp_core.metrics import OccupancyMetric
from vogs_cp_core.splatting import (
    EmptyGaussian,
    SplatPairs,
    finish,
    label_flips,
    pair_coefficients,
    splat,
    support_pairs,
)

log = logging.getLogger(__name__)

__all__ = ["CavSample", "EgoSample", "TrainConfig", "Trainer", "encode", "load_samples", "lr_factor", "train"]


# --------------------------------------------------------------------------- data


def load_samples(
    data: str | Path,
    *,
    split: str,
    image_size: tuple[int, int],
    grid: VoxelGrid,
    egos: str = "all",
    max_frames: int | None = None,
    gt_mode: str = "surface",
) -> list[EgoSample]:
    """Every (scenario, ego, timestamp) of a split, in memory (evaluation of a small split; training
    streams through ``train_data.FrameDataset``). egos, max_frames: ``train_data.split_index``; gt_mode:
    the ground truth's "surface" or "observed" space (scenarios.gt)."""
    from vogs_cp.scenarios.gt import cavs_in_range, collaborative_gt, ego_gt

    jobs = split_index(data, split=split, egos=egos, max_frames=max_frames)
    cache: dict[tuple[str, str, str], CavSample] = {}  # a CAV frame is shared by the samples that hold it

    def cav(sc, c: str, ts: str) -> CavSample:
        key = (sc.id, c, ts)
        if key not in cache:
            cache[key] = cav_sample(sc, c, ts, image_size)
        return cache[key]

    samples = []
    for sc, ego, ts in _progress(jobs, desc=f"load {split}"):
        others = tuple(cav(sc, c, ts) for c in cavs_in_range(sc, ego, ts) if c != ego)
        samples.append(EgoSample(key=f"{sc.id}/{ego}/{ts}", ego=cav(sc, ego, ts), others=others,
                                 gt_ego=ego_gt(sc, ego, ts, grid, mode=gt_mode),
                                 gt_collab=collaborative_gt(sc, ego, ts, grid, mode=gt_mode)))
    return samples


def _progress(items, *, desc: str, disable: bool = False):
    from tqdm import tqdm

    return tqdm(items, desc=desc, dynamic_ncols=True, leave=False, disable=disable)


def encode(model: nn.Module, cavs: Sequence[CavSample], device: torch.device) -> list[Gaussians]:
    """Run the encoder on several CAVs at once -> one Gaussians per CAV, in its own LiDAR frame."""
    images = torch.stack([c.images for c in cavs]).to(device).float().div_(255.0)  # [B, 4, 3, H, W]
    l2i = torch.stack([c.lidar_to_image for c in cavs]).to(device)  # [B, 4, 4, 4]
    return model(images, l2i)


def received_in_ego_frame(
    gaussians: Sequence[Gaussians], senders: Sequence[CavSample], ego: CavSample, grid: VoxelGrid
) -> list[Gaussians]:
    """Package each sender's Gaussians for the ego: transform into its frame and cull to its grid (the ROI)."""
    out = []
    for g, s in zip(gaussians, senders):
        t = relative_transform(s.lidar_to_world, ego.lidar_to_world)  # [4, 4] sender -> ego
        moved = transform_gaussians(g, t)
        out.append(cull_to_roi(moved, grid.range_min, grid.range_max)[0])
    return out


def receiver_view(cav: CavSample):
    """The ``protocol.ReceiverView`` of a CAV's cameras at the size of its sample's images: what a sender ranks
    its Gaussians by (the view policies, ``protocol.VIEW_POLICIES``) once they are in this CAV's frame."""
    from vogs_cp.protocol.visibility import ReceiverView

    h, w = cav.images.shape[-2:]
    sizes = torch.tensor([[float(w), float(h)]] * cav.lidar_to_image.shape[0], dtype=torch.float64)
    return ReceiverView(cav.lidar_to_image.double(), sizes)


# --------------------------------------------------------------------------- schedule


def lr_factor(step: int, *, warmup: int, total: int) -> float:
    """Linear warm-up to 1 over `warmup` steps, then cosine decay to 0 at `total`."""
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


class Trainer:
    """Optimises one module (encoder or fusion) with AdamW, warm-up + cosine, clipping and accumulation.

    The schedule position is the step count, or, under a time limit, whichever of steps and elapsed time
    is further along, so that a run cut by its time budget still ends its cosine at a low rate.
    """

    def __init__(self, params: list[nn.Parameter], cfg: TrainConfig) -> None:
        self.params = [p for p in params if p.requires_grad]
        self.cfg = cfg
        decay = [p for p in self.params if p.dim() >= 2]
        no_decay = [p for p in self.params if p.dim() < 2]
        self.opt = torch.optim.AdamW(
            [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
            lr=cfg.lr,
        )
        self.step = 0
        self.lr = cfg.lr * lr_factor(0, warmup=cfg.warmup, total=cfg.steps)

    def update(self, micro_losses: Iterator[Tensor], *, time_fraction: float = 0.0) -> tuple[float, float]:
        """Backward each micro-batch loss (already divided by accum), clip, step -> (loss, grad norm)."""
        position = max(self.step, int(time_fraction * self.cfg.steps))
        self.lr = self.cfg.lr * lr_factor(position, warmup=self.cfg.warmup, total=self.cfg.steps)
        for group in self.opt.param_groups:
            group["lr"] = self.lr
        total = 0.0
        for loss in micro_losses:
            loss.backward()
            total += float(loss.detach())
        norm = float(torch.nn.utils.clip_grad_norm_(self.params, self.cfg.clip))
        self.opt.step()
        self.opt.zero_grad(set_to_none=True)
        self.step += 1
        return total, norm

    def state(self) -> dict:
        return {"step": self.step, "optimizer": self.opt.state_dict()}

    def load_state(self, state: dict) -> None:
        self.opt.load_state_dict(state["optimizer"])
        self.step = int(state["step"])


def state_path(out: Path) -> Path:
    return out.with_name(out.name + ".state.pt")


def log_path(out: Path) -> Path:
    return out.with_name(out.name + ".log.jsonl")


def best_path(out: Path) -> Path:
    """Beside --out: runs/single.pt -> runs/single.best.pt."""
    return out.with_name(out.stem + ".best" + out.suffix)


# --------------------------------------------------------------------------- processes


@dataclass(frozen=True)
class Processes:
    """This process's place in a torchrun job (rank 0 of 1 when run alone)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    started_group: bool = False  # this run started the process group (and ends it)

    @property
    def main(self) -> bool:
        return self.rank == 0


def join_processes(device: str) -> Processes:
    """Rank and world size from torchrun's environment (RANK, WORLD_SIZE, LOCAL_RANK); with more than one
    process, the process group (NCCL on CUDA, gloo on the CPU) is started here unless it was already."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    start = world > 1 and not torch.distributed.is_initialized()
    if start:
        torch.distributed.init_process_group(backend="nccl" if device.startswith("cuda") else "gloo")
    return Processes(int(os.environ.get("RANK", "0")), world, int(os.environ.get("LOCAL_RANK", "0")), start)


def _mean_over_processes(values: list[float], procs: Processes, *, op: str = "mean") -> list[float]:
    if procs.world == 1:
        return values
    t = torch.tensor(values, dtype=torch.float64)
    torch.distributed.all_reduce(t, op=torch.distributed.ReduceOp.MAX if op == "max" else torch.distributed.ReduceOp.SUM)
    return (t if op == "max" else t / procs.world).tolist()


def _barrier(procs: Processes) -> None:
    if procs.world > 1:
        torch.distributed.barrier()


# --------------------------------------------------------------------------- the three trained modules


class _Stage(abc.ABC):
    """What one stage trains: ``module`` (saved as ``key`` of the checkpoint), ``net`` (the module, under
    DDP when there are several processes), its per-frame logits and the ground truth they are scored on."""

    parts = "ego"
    key = "encoder"

    def __init__(self, module: nn.Module, *, grid: VoxelGrid, device: torch.device, radius_sigmas: float,
                 amp: bool) -> None:
        self.module = module
        self.local: nn.Module = module  # what logits() is given for validation (one process, no DDP)
        self.net: nn.Module = module  # what it is given for training (``_replicated``)
        self.grid, self.device, self.radius_sigmas = grid, device, radius_sigmas
        self.amp = amp and device.type == "cuda"

    def autocast(self):
        """bf16 for the encoder's convolutions and linear layers on CUDA; splatting and the loss stay float32."""
        if not self.amp:
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16)

    @abc.abstractmethod
    def logits(self, net: nn.Module, samples: list[EgoSample]) -> list[Tensor]:  # per frame [X, Y, Z, 13]
        """The stage's logits of each sample's frame (its subclasses: the single and the collaborative stage)."""

    def target(self, s: EgoSample) -> Tensor:
        return s.gt_collab

    def loss(self, net: nn.Module, samples: list[EgoSample]) -> Tensor:
        logits = self.logits(net, samples)
        return sum(occupancy_loss(x, self.target(s).to(self.device)) for x, s in zip(logits, samples)) / len(samples)

    def checkpoint_part(self, ckpt: dict) -> None:
        ckpt[self.key] = _cpu_state(self.module)


class _EncoderStage(_Stage):
    """--stage single: the encoder on the ego's cameras, scored on the ego's own GT."""

    def logits(self, net, samples):
        with self.autocast():
            gs = encode(net, [s.ego for s in samples], self.device)
        empty = EmptyGaussian(weight=self.module.empty_weight)
        return [splat(g.to(dtype=torch.float32), self.grid, empty=empty, radius_sigmas=self.radius_sigmas,
                      backend="torch") for g in gs]

    def target(self, s):
        return s.gt_ego


class _NaiveStage(_Stage):
    """--stage collab --fusion naive: stacking trained end to end, a copy of the encoder fine-tuned on the
    stacked scene (every CAV of the micro-batch in one encoder forward)."""

    parts = "collab"
    key = "naive_encoder"

    def logits(self, net, samples):
        cavs = [c for s in samples for c in (s.ego, *s.others)]
        with self.autocast():
            gs = [g.to(dtype=torch.float32) for g in encode(net, cavs, self.device)]
        empty = EmptyGaussian(weight=self.module.empty_weight)
        out, at = [], 0
        for s in samples:
            mine, at = gs[at:at + 1 + len(s.others)], at + 1 + len(s.others)
            stacked = fuse_variant("naive", mine[0], received_in_ego_frame(mine[1:], s.others, s.ego, self.grid))
            out.append(splat(stacked, self.grid, empty=empty, radius_sigmas=self.radius_sigmas, backend="torch"))
        return out


class _FusedLogits(nn.Module):
    """The fusion module's logits from a cached frame (``fused_logits``) as a forward, for DDP."""

    def __init__(self, fusion: CrossAgentFusion, *, grid: VoxelGrid, empty: EmptyGaussian, radius_sigmas: float):
        super().__init__()
        self.fusion, self.grid, self.empty, self.radius_sigmas = fusion, grid, empty, radius_sigmas

    def forward(self, frame: tuple) -> Tensor:
        return fused_logits(self.fusion, *frame, grid=self.grid, empty=self.empty, radius_sigmas=self.radius_sigmas)


BUDGET_SHARE = (0.15, 0.4)  # --budget-augment: the share of each sender's set a cut frame keeps, uniform


class _BudgetCut:
    """--budget-augment P: with probability P a training frame's received sets are each cut to their first
    share (``BUDGET_SHARE``) by the ``lacks-rare`` ranking, as a sender under a byte budget sends them, so the
    fusion also learns from the sparse sets a budget leaves. Training steps only: validation (without
    gradient) sees the whole sets."""

    def __init__(self, probability: float, *, seed: int) -> None:
        self.probability = float(probability)
        self.rng = np.random.default_rng(seed)

    def __call__(self, received: list[Gaussians], ego: CavSample) -> list[Gaussians]:
        if self.probability <= 0 or not torch.is_grad_enabled() or self.rng.random() >= self.probability:
            return received
        from vogs_cp.protocol.visibility import lacks_order

        view = receiver_view(ego)
        out = []
        for g in received:
            keep = int(round(self.rng.uniform(*BUDGET_SHARE) * len(g)))
            order = lacks_order(g, view, rare=True)[:keep]
            out.append(g[torch.sort(order).values.to(g.means.device)])
        return out


class _LearnedStage(_Stage):
    """--stage collab --fusion learned: the fusion module over the frozen single-agent encoder's Gaussians.
    Which Gaussians the module touches depends on the means alone (``CrossAgentFusion.plan``), so each
    frame's plan and the additive splat sums of its fixed part are computed once a step, without gradient,
    and the module's output alone is splatted (the same loss as splatting the fused set whole; tested)."""

    parts = "collab"
    key = "fusion"

    def __init__(self, fusion: CrossAgentFusion, encoder: GaussianEncoder, *, budget_cut: _BudgetCut, **kw) -> None:
        self.encoder, self.budget_cut = encoder, budget_cut
        self.empty = EmptyGaussian(weight=float(encoder.empty_weight.detach()))
        super().__init__(fusion, **kw)
        self.local = self.net = _FusedLogits(fusion, grid=self.grid, empty=self.empty,
                                             radius_sigmas=self.radius_sigmas)

    def logits(self, net, samples):
        cavs = [c for s in samples for c in (s.ego, *s.others)]
        with torch.no_grad():
            gs = encode(self.encoder, cavs, self.device)
        out, at = [], 0
        for s in samples:
            mine, at = gs[at:at + 1 + len(s.others)], at + 1 + len(s.others)
            received = Gaussians.cat(self.budget_cut(received_in_ego_frame(mine[1:], s.others, s.ego, self.grid), s.ego))
            with torch.no_grad():
                frame = cache_fusion_frame(self.module, mine[0], received, self.grid, self.radius_sigmas)
            out.append(net(frame))
        return out

    def checkpoint_part(self, ckpt: dict) -> None:
        ckpt["fusion"] = _cpu_state(self.module)
        ckpt["fusion_config"] = self.module.config()


class _JointLogits(nn.Module):
    """The encoder and the fusion module as one forward (for DDP): samples -> per frame (the fused scene's
    logits, the ego's own Gaussians' logits or None)."""

    def __init__(self, encoder: GaussianEncoder, fusion: CrossAgentFusion, *, stage: _Stage, own: bool,
                 budget_cut: _BudgetCut) -> None:
        super().__init__()
        self.encoder, self.fusion, self.own, self.budget_cut = encoder, fusion, own, budget_cut
        self._stage = (stage,)  # its grid, device and autocast; a tuple, so that it is not a submodule

    def forward(self, samples: list[EgoSample]) -> list[tuple[Tensor, Tensor | None]]:
        stage = self._stage[0]
        cavs = [c for s in samples for c in (s.ego, *s.others)]
        with stage.autocast():
            gs = [g.to(dtype=torch.float32) for g in encode(self.encoder, cavs, stage.device)]
        empty = EmptyGaussian(weight=self.encoder.empty_weight)
        out, at = [], 0
        for s in samples:
            mine, at = gs[at:at + 1 + len(s.others)], at + 1 + len(s.others)
            received = Gaussians.cat(self.budget_cut(received_in_ego_frame(mine[1:], s.others, s.ego, stage.grid),
                                                     s.ego))
            fused = splat(self.fusion(mine[0], received), stage.grid, empty=empty,
                          radius_sigmas=stage.radius_sigmas, backend="torch")
            own = None
            if self.own:
                own = splat(mine[0], stage.grid, empty=empty, radius_sigmas=stage.radius_sigmas, backend="torch")
            out.append((fused, own))
        return out


class _JointStage(_Stage):
    """--stage collab --fusion learned --joint: the encoder and the fusion module trained together, end to end
    through the fused scene (the paper trains all of its components so), on the collaborative GT; the ego's
    own Gaussians are also scored on its own GT (--single-gt ego) or on the collaborative one (collab, the
    GT the run's `single` column is scored on), weighted by --single-weight, so that the one encoder stays
    the single-agent one that column and every sender use."""

    parts = "collab"
    key = "encoder"

    def __init__(self, fusion: CrossAgentFusion, encoder: GaussianEncoder, *, single_weight: float,
                 budget_cut: _BudgetCut, single_gt: str = "ego", **kw) -> None:
        self.encoder, self.fusion, self.single_weight = encoder, fusion, float(single_weight)
        self.single_gt = single_gt
        super().__init__(_JointLogits(encoder, fusion, stage=self, own=self.single_weight > 0, budget_cut=budget_cut),
                         **kw)

    def logits(self, net, samples):
        return [fused for fused, _ in net(samples)]

    def loss(self, net, samples):
        total = 0.0
        for (fused, own), s in zip(net(samples), samples):
            total = total + occupancy_loss(fused, s.gt_collab.to(self.device))
            if own is not None:
                gt = s.gt_ego if self.single_gt == "ego" else s.gt_collab
                total = total + self.single_weight * occupancy_loss(own, gt.to(self.device))
        return total / len(samples)

    def checkpoint_part(self, ckpt: dict) -> None:
        ckpt["encoder"] = _cpu_state(self.encoder)
        ckpt["fusion"] = _cpu_state(self.fusion)
        ckpt["fusion_config"] = self.fusion.config()


def _replicated(stage: _Stage, procs: Processes) -> None:
    """stage.net under DDP when there are several processes (gradients averaged over them)."""
    if procs.world == 1:
        return
    from torch.nn.parallel import DistributedDataParallel

    ids = [stage.device.index] if stage.device.type == "cuda" else None
    # the encoder's empty_weight is read outside forward, which find_unused_parameters would mark unused
    # too early; every encoder parameter takes part in every step. The fusion module's heads may not.
    stage.net = DistributedDataParallel(stage.local, device_ids=ids,
                                        find_unused_parameters=isinstance(stage, (_LearnedStage, _JointStage)))


# --------------------------------------------------------------------------- the run


def train(cfg: TrainConfig, *, resume: bool = False) -> dict:
    """Run one stage; writes cfg.out (and its .state.pt, .log.jsonl, .best.pt) and returns the checkpoint dict."""
    if cfg.stage not in STAGES:
        raise VogsCpError(f"--stage must be one of {STAGES}, got {cfg.stage!r}")
    if cfg.stage == "collab" and cfg.fusion not in COLLAB_FUSIONS:
        raise VogsCpError(f"--fusion must be one of {COLLAB_FUSIONS}, got {cfg.fusion!r}")
    given = [f"--{name.replace('_', '-')}" for name in FUSION_FIELDS if getattr(cfg, name) is not None]
    if given and (cfg.stage, cfg.fusion) != ("collab", "learned"):
        raise VogsCpError(f"{' and '.join(given)}: settings of the learned fusion module, for --stage collab "
                          "--fusion learned only")
    if cfg.joint and (cfg.stage, cfg.fusion) != ("collab", "learned"):
        raise VogsCpError("--joint trains the encoder with the learned fusion: for --stage collab --fusion learned only")
    if not 0 <= cfg.budget_augment <= 1:
        raise VogsCpError(f"--budget-augment must be a probability from 0 to 1, got {cfg.budget_augment}")
    if cfg.budget_augment and (cfg.stage, cfg.fusion) != ("collab", "learned"):
        raise VogsCpError("--budget-augment cuts what the learned fusion receives: for --stage collab --fusion "
                          "learned only")
    if cfg.single_weight < 0:
        raise VogsCpError(f"--single-weight must be >= 0, got {cfg.single_weight}")
    if cfg.single_gt not in SINGLE_GTS:
        raise VogsCpError(f"--single-gt must be one of {', '.join(SINGLE_GTS)}, got {cfg.single_gt!r}")
    if cfg.single_gt != "ego" and not cfg.joint:
        raise VogsCpError(f"--single-gt {cfg.single_gt}: the GT of --joint's loss on the ego's own Gaussians; for "
                          "--joint runs only")
    if cfg.single_gt != "ego" and cfg.single_weight == 0:
        raise VogsCpError(f"--single-gt {cfg.single_gt} needs --single-weight > 0 (0 turns that loss off)")
    if cfg.fusion_radius is not None and not cfg.fusion_radius > 0:
        raise VogsCpError(f"--fusion-radius must be > 0 (metres), got {cfg.fusion_radius}")
    if cfg.pooling is not None and cfg.pooling not in POOLINGS:
        raise VogsCpError(f"--pooling must be one of {', '.join(POOLINGS)}, got {cfg.pooling!r}")
    if cfg.val_split in ("train", "test"):
        raise VogsCpError(f"--val-split {cfg.val_split}: choices are made on a split of their own; the training "
                          "split is trained on and the test split is read only by `vogs-cp eval`")
    procs = join_processes(resolve_device(cfg.device))
    device = torch.device(resolve_device(cfg.device))
    if device.type == "cuda" and procs.world > 1:
        device = torch.device("cuda", procs.local_rank)
        torch.cuda.set_device(device)
    torch.manual_seed(cfg.seed)
    out = Path(cfg.out)
    grid = VoxelGrid()
    state = None
    if resume:
        if not state_path(out).is_file():
            raise VogsCpError(f"--resume: no training state at {state_path(out)}")
        state = torch.load(state_path(out), map_location="cpu", weights_only=True)
        base = load_checkpoint(out)
    elif cfg.stage == "collab":
        if cfg.init is None:
            raise VogsCpError("--stage collab starts from the single-agent checkpoint: pass --init CKPT")
        base = load_checkpoint(cfg.init)
    else:  # single: from scratch, or fine-tuning the encoder of --init (on new data, with a fresh schedule)
        base = load_checkpoint(cfg.init) if cfg.init is not None else None
    if cfg.stage == "single":
        stage, ckpt, frames = _single_stage(cfg, base=base, state=state, grid=grid, device=device)
    else:
        stage, ckpt, frames = _collab_stage(cfg, base=base, grid=grid, device=device)
    if not resume:
        _keep_earlier_entry(ckpt, _stage_name(cfg))
    if cfg.epochs is not None:
        cfg = replace(cfg, steps=max(1, math.ceil(cfg.epochs * len(frames) / (cfg.batch * cfg.accum))))
        log.info("%g epochs of %d frames at a global batch of %d: %d steps", cfg.epochs, len(frames),
                 cfg.batch * cfg.accum, cfg.steps)
    _replicated(stage, procs)
    trainer = Trainer(list(stage.module.parameters()), cfg)
    if state is not None:
        trainer.load_state(state)
    if procs.main:
        log.info("%s: %d training frames, %d parameters, %d process(es), global batch %d x %d accumulated",
                 _stage_name(cfg), len(frames), sum(p.numel() for p in stage.module.parameters()), procs.world,
                 cfg.batch, cfg.accum)
    val = _validation_frames(cfg, stage, grid)
    metrics = _run_loop(cfg, trainer, stage, frames, val, ckpt, procs, state)
    if procs.main:
        log.info("%s done: %s", _stage_name(cfg), metrics)
    _barrier(procs)
    if procs.started_group:
        torch.distributed.destroy_process_group()
    return ckpt


def _stage_name(cfg: TrainConfig) -> str:
    if cfg.stage == "single":
        return "single-finetune" if cfg.init is not None else "single"  # the run --init came from keeps its entry
    return f"collab-{cfg.fusion}" + ("-joint" if cfg.joint and cfg.fusion == "learned" else "")


def _log_stage(ckpt: dict, cfg: TrainConfig, metrics: dict) -> None:
    ckpt.setdefault("history", {})[_stage_name(cfg)] = {"config": cfg.to_dict(), "metrics": metrics}


def _keep_earlier_entry(ckpt: dict, name: str) -> None:
    """A run (not a resume) of a stage whose entry the checkpoint it starts from already has: that entry
    stays, under the stage's name and the next free number (``<name>.1`` first), so a chain of fine-tunes
    keeps every run's settings; the run's own entry then takes the name."""
    history = ckpt.setdefault("history", {})
    if name not in history:
        return
    numbers = [int(key[len(name) + 1:]) for key in history
               if key.startswith(f"{name}.") and key[len(name) + 1:].isdigit()]
    history[f"{name}.{max(numbers, default=0) + 1}"] = history.pop(name)


def _validation_frames(cfg: TrainConfig, stage: _Stage, grid: VoxelGrid) -> FrameDataset | None:
    if not cfg.val_split or not cfg.val_every:
        return None
    if not has_split(cfg.data, cfg.val_split):
        log.warning("%s has no %r split: no validation, no best checkpoint (generate one, or --val-split none)",
                    cfg.data, cfg.val_split)
        return None
    index = split_index(cfg.data, split=cfg.val_split, egos="dataset", max_frames=cfg.val_frames)
    return FrameDataset(index, image_size=stage_image_size(stage), grid=grid, parts=stage.parts)


def stage_image_size(stage: _Stage) -> tuple[int, int]:
    encoder = stage.encoder if isinstance(stage, (_LearnedStage, _JointStage)) else stage.module
    return tuple(encoder.cfg.image_size)


def validate(stage: _Stage, frames: FrameDataset, *, workers: int, batch: int = 1) -> dict:
    """Mean loss and the occupancy scores of the stage's prediction over the frames (its training target:
    the ego's GT in the single stage, the collaborative GT in the collab stage)."""
    metric, losses = OccupancyMetric(), []
    with torch.no_grad():
        for samples in in_order(frames, workers=workers, batch=batch):
            for logits, s in zip(stage.logits(stage.local, samples), samples):
                target = stage.target(s)
                losses.append(float(occupancy_loss(logits, target.to(stage.device))))
                metric.update(logits_to_labels(logits).cpu(), target)
    scores = metric.compute()
    return {"loss": float(np.mean(losses)), "miou": scores["miou"], "iou": scores["iou"], "frames": len(losses)}


class _Log:
    """<out>.log.jsonl: one JSON object per step and per validation (rank 0 only)."""

    def __init__(self, path: Path, enabled: bool, *, fresh: bool) -> None:
        self.path, self.enabled = path, enabled
        if enabled and fresh and path.exists():
            path.unlink()

    def write(self, row: dict) -> None:
        if self.enabled:
            with self.path.open("a") as f:
                f.write(json.dumps(row) + "\n")


def _run_loop(cfg: TrainConfig, trainer: Trainer, stage: _Stage, frames: FrameDataset, val: FrameDataset | None,
              ckpt: dict, procs: Processes, state: dict | None) -> dict:
    """Micro-batches from the stream, DDP-synchronised steps, validation, checkpoints and the time limit."""
    from tqdm import tqdm

    out = Path(cfg.out)
    global_batch = cfg.batch * cfg.accum
    position = int(state.get("position", trainer.step * global_batch)) if state else 0
    best = state.get("best_val_miou") if state else None
    sampler = GlobalBatchSampler(len(frames), batch=cfg.batch, seed=cfg.seed, start=position, rank=procs.rank,
                                 world=procs.world)
    micro_batches = iter(batch_loader(frames, sampler, workers=cfg.workers))
    run_log = _Log(log_path(out), procs.main, fresh=state is None)
    losses: list[float] = []
    last_val: dict | None = None
    t0 = time.monotonic()
    end = min(cfg.steps, cfg.stop_at) if cfg.stop_at else cfg.steps
    bar = tqdm(total=end, initial=trainer.step, desc=f"train {cfg.stage}", dynamic_ncols=True, disable=not procs.main)

    def micro_losses() -> Iterator[Tensor]:
        # Trainer.update calls backward on each before asking for the next, so the backward of every micro-
        # batch but the last runs inside no_sync (DDP then averages the summed gradients once a step).
        for m in range(cfg.accum):
            batch = next(micro_batches)
            sync = m == cfg.accum - 1 or not hasattr(stage.net, "no_sync")
            with contextlib.nullcontext() if sync else stage.net.no_sync():
                yield stage.loss(stage.net, batch) / cfg.accum

    def save(metrics: dict, *, best_too: bool = False) -> None:
        stage.checkpoint_part(ckpt)
        _log_stage(ckpt, cfg, metrics)
        save_checkpoint(out, ckpt)
        save_checkpoint(state_path(out), {**trainer.state(), "position": position, "global_batch": global_batch,
                                          "processes": procs.world, "best_val_miou": best})
        if best_too:
            save_checkpoint(best_path(out), ckpt)

    while trainer.step < end:
        fraction = (time.monotonic() - t0) / cfg.time_limit_s if cfg.time_limit_s else 0.0
        fraction = _mean_over_processes([fraction], procs, op="max")[0]  # every process on the same lr
        loss, norm = trainer.update(micro_losses(), time_fraction=fraction)
        loss = _mean_over_processes([loss], procs)[0]
        position += global_batch
        losses.append(loss)
        bar.update(1)
        bar.set_postfix(loss=f"{loss:.3f}", avg=f"{np.mean(losses[-50:]):.3f}", lr=f"{trainer.lr:.2e}")
        elapsed = time.monotonic() - t0
        run_log.write({"step": trainer.step, "loss": loss, "lr": trainer.lr, "grad_norm": norm, "position": position,
                       "wall_s": round(elapsed, 2)})
        out_of_time = fraction >= 1.0 or (cfg.time_limit_s is not None and procs.world == 1
                                          and elapsed > cfg.time_limit_s)
        last = trainer.step == end or out_of_time
        improved = False
        if val is not None and (trainer.step % cfg.val_every == 0 or last):
            if procs.main:
                last_val = validate(stage, val, workers=cfg.workers, batch=max(1, cfg.batch // procs.world))
                run_log.write({"step": trainer.step, **{f"val_{k}": v for k, v in last_val.items()}})
                log.info("step %d: validation loss %.4f, mIoU %s", trainer.step, last_val["loss"], last_val["miou"])
                improved = last_val["miou"] is not None and (best is None or last_val["miou"] > best)
                if improved:
                    best = last_val["miou"]
            _barrier(procs)
        if procs.main and (trainer.step % cfg.checkpoint_every == 0 or last or improved):
            save(_metrics(losses, trainer, elapsed, last_val, best), best_too=improved)
        if out_of_time:
            if procs.main:
                log.info("time limit of %.0f s reached at step %d", cfg.time_limit_s, trainer.step)
            break
    bar.close()
    return _metrics(losses, trainer, time.monotonic() - t0, last_val, best)


def _metrics(losses: list[float], trainer: Trainer, elapsed: float, val: dict | None = None,
             best: float | None = None) -> dict:
    first = float(np.mean(losses[:20])) if losses else None
    last = float(np.mean(losses[-50:])) if losses else None
    out = {"steps": trainer.step, "loss_first20": first, "loss_last50": last, "wall_s": round(elapsed, 1)}
    if val is not None:
        out.update(val_loss=val["loss"], val_miou=val["miou"], val_iou=val["iou"], best_val_miou=best)
    return out


def _training_frames(cfg: TrainConfig, *, image_size, grid: VoxelGrid, parts: str) -> FrameDataset:
    index = split_index(cfg.data, split="train", max_frames=cfg.max_frames)
    if parts == "collab":  # a frame without a neighbour in range teaches the fusion nothing
        from vogs_cp.scenarios.gt import cavs_in_range

        index = [(sc, ego, ts) for sc, ego, ts in index if len(cavs_in_range(sc, ego, ts)) > 1]
        if not index:
            raise VogsCpError(f"{cfg.data}: no training frame has a neighbour in range; the collab stage needs some")
    return FrameDataset(index, image_size=image_size, grid=grid, parts=parts)


def _single_stage(cfg: TrainConfig, *, base: dict | None, state: dict | None, grid: VoxelGrid, device):
    weights = None
    if base is not None:
        enc_cfg, weights = _truncated(EncoderConfig.from_dict(base["encoder_config"]), base["encoder"],
                                      cfg.encoder_overrides.get("num_blocks"), source=cfg.init)
    else:
        enc_cfg = EncoderConfig(num_gaussians=cfg.num_gaussians or EncoderConfig.num_gaussians,
                                image_size=tuple(cfg.image_size or EncoderConfig.image_size),
                                **cfg.encoder_overrides)
    frames = _training_frames(cfg, image_size=enc_cfg.image_size, grid=grid, parts="ego")
    if weights is not None and state is None:  # (a resumed run's checkpoint has its anchors already)
        ranked = (s for batch in in_order(frames, workers=cfg.workers) for s in batch)
        enc_cfg, weights = _pruned(enc_cfg, weights, cfg.num_gaussians, ranked, grid=grid,
                                   radius_sigmas=cfg.radius_sigmas, source=cfg.init)
    model = GaussianEncoder(enc_cfg)
    if weights is not None:
        model.load_state_dict(weights)
    model.to(device).train()
    stage = _EncoderStage(model, grid=grid, device=device, radius_sigmas=cfg.radius_sigmas, amp=cfg.amp)
    ckpt = {
        "format": CHECKPOINT_FORMAT,
        "encoder_config": enc_cfg.to_dict(),
        "splat": {"radius_sigmas": cfg.radius_sigmas},
        # the collab entries of a base belong to its fusion, which this checkpoint does not carry
        "history": {k: v for k, v in base.get("history", {}).items() if k.startswith("single")} if base else {},
    }
    return stage, ckpt, frames


def _collab_stage(cfg: TrainConfig, *, base: dict, grid: VoxelGrid, device):
    enc_cfg = EncoderConfig.from_dict(base["encoder_config"])
    frames = _training_frames(cfg, image_size=enc_cfg.image_size, grid=grid, parts="collab")
    ckpt = copy.copy(base)
    ckpt["history"] = dict(base.get("history", {}))
    radius_sigmas = splat_radius(base)
    common = {"grid": grid, "device": device, "radius_sigmas": radius_sigmas, "amp": cfg.amp}
    if cfg.fusion == "learned":
        settings = {key: getattr(cfg, name) for name, key in (("fusion_radius", "radius"), ("pooling", "pooling"))
                    if getattr(cfg, name) is not None}  # the flags given; the rest the checkpoint's or the module's
        if cfg.matched is not None:
            settings["absorb_matched"] = cfg.matched == "absorb"
        fusion = CrossAgentFusion(**settings)
        if "fusion" in base and "fusion_config" in base:
            fusion = CrossAgentFusion(**{**fusion_kwargs(base["fusion_config"]), **settings})
            _load_fusion(fusion, base["fusion"], source=cfg.init)
        if settings:
            log.info("learned fusion: %s (the checkpoint's: %s)", fusion.config(), base.get("fusion_config"))
        encoder = encoder_from_checkpoint(base).to(device)
        cut = _BudgetCut(cfg.budget_augment, seed=cfg.seed)
        if cfg.joint:
            stage = _JointStage(fusion.to(device).train(), encoder.train(), single_weight=cfg.single_weight,
                                single_gt=cfg.single_gt, budget_cut=cut, **common)
        else:
            stage = _LearnedStage(fusion.to(device).train(), encoder, budget_cut=cut, **common)
    else:
        key = "naive_encoder" if "naive_encoder" in base else "encoder"
        model = GaussianEncoder(enc_cfg)
        model.load_state_dict(base[key])
        stage = _NaiveStage(model.to(device).train(), **common)
    return stage, ckpt, frames


def _load_fusion(fusion: CrossAgentFusion, weights: dict, *, source: str | None) -> None:
    """A checkpoint's fusion weights into ``fusion``; a module that keeps the matched received Gaussians where
    the checkpoint's absorbed them starts its matched head at zero (the checkpoint has none)."""
    missing, unexpected = fusion.load_state_dict(weights, strict=False)
    new = [k for k in missing if not k.startswith("matched.")]
    if new or unexpected:
        raise VogsCpError(f"{source}: its fusion weights do not fit the module (missing {new}, unexpected "
                          f"{unexpected})")
    if missing:
        log.info("the matched received Gaussians' head starts at zero (the fusion of %s absorbed them)", source)


def _truncated(enc_cfg: EncoderConfig, weights: dict, num_blocks: int | None, *,
               source: str | None) -> tuple[EncoderConfig, dict]:
    """The encoder of a checkpoint with only its first ``num_blocks`` refinement blocks (None: all of
    them): every other weight as it was, the later blocks' dropped, the last kept block now the
    supervised one."""
    if num_blocks is None or num_blocks == enc_cfg.num_blocks:
        return enc_cfg, weights
    if num_blocks > enc_cfg.num_blocks:
        raise VogsCpError(f"--num-blocks {num_blocks}: the encoder of {source} has {enc_cfg.num_blocks} refinement "
                          "blocks; with --init an encoder can keep fewer of them, not gain new ones")
    dropped = tuple(f"blocks.{i}." for i in range(num_blocks, enc_cfg.num_blocks))
    kept = {k: v for k, v in weights.items() if not k.startswith(dropped)}
    log.info("keeping the first %d of the %d refinement blocks of %s", num_blocks, enc_cfg.num_blocks, source)
    return replace(enc_cfg, num_blocks=num_blocks), kept


ANCHOR_PARAMETERS = ("anchor_means", "anchor_scales", "anchor_rots", "anchor_opacity", "anchor_semantics", "anchor_feat")


def _pruned(enc_cfg: EncoderConfig, weights: dict, num_gaussians: int | None, samples: Iterable[EgoSample], *,
            grid: VoxelGrid, radius_sigmas: float, source: str | None) -> tuple[EncoderConfig, dict]:
    """The encoder of a checkpoint with only the ``num_gaussians`` anchors whose Gaussians decide the
    most voxel labels on the training samples (``label_flips`` against each frame's own ground truth,
    summed; ties to the lower index), kept in their order; every other weight as it was (None or the
    checkpoint's count: unchanged). Fine-tuning then learns to cover what the dropped ones held."""
    if num_gaussians is None or num_gaussians == enc_cfg.num_gaussians:
        return enc_cfg, weights
    if num_gaussians > enc_cfg.num_gaussians:
        raise VogsCpError(f"--num-gaussians {num_gaussians}: the encoder of {source} has {enc_cfg.num_gaussians} "
                          "anchors; with --init an encoder can keep fewer of them, not gain new ones")
    model = GaussianEncoder(enc_cfg)
    model.load_state_dict(weights)
    model.eval()
    empty = EmptyGaussian(weight=float(model.empty_weight.detach()))
    flips = torch.zeros(enc_cfg.num_gaussians, dtype=torch.float64)
    seen = 0
    with torch.no_grad():
        for s in _progress(samples, desc="rank anchors"):
            seen += 1
            g = encode(model, [s.ego], torch.device("cpu"))[0]
            flips += label_flips(g, grid, empty=empty, gt=s.gt_ego, radius_sigmas=radius_sigmas)
    order = torch.argsort(-flips, stable=True)  # most labels decided first
    keep = torch.sort(order[:num_gaussians]).values
    log.info("keeping the %d of the %d anchors of %s that decide the most voxel labels on %d training frames "
             "(%.1f %% of the label flips)", num_gaussians, enc_cfg.num_gaussians, source, seen,
             100.0 * float(flips[keep].sum() / flips.sum().clamp(min=1.0)))
    kept = {k: (v.index_select(0, keep) if k in ANCHOR_PARAMETERS else v) for k, v in weights.items()}
    return replace(enc_cfg, num_gaussians=num_gaussians), kept


def cache_fusion_frame(fusion: CrossAgentFusion, ego: Gaussians, received: Gaussians, grid: VoxelGrid,
                  radius_sigmas: float) -> tuple:
    """(ego, received, plan, fixed sums [X, Y, Z, 13], support pairs of the refined kept received
    Gaussians or None) of one training frame; see fused_logits."""
    plan = fusion.plan(ego, received)
    fixed = [ego[~plan.changed]]
    pairs = None
    kept = fusion.kept_received(plan)
    if kept is not None and fusion.refine_unmatched:  # geometry kept: their sums are linear in a c
        pairs = support_pairs(received[kept], grid, radius_sigmas=radius_sigmas)
    elif kept is not None:
        fixed.append(received[kept])
    sums = splat(Gaussians.cat(fixed), grid, radius_sigmas=radius_sigmas)
    return ego, received, plan, sums, pairs


def fused_logits(fusion: CrossAgentFusion, ego: Gaussians, received: Gaussians, plan, fixed_sums: Tensor,
                 unmatched_pairs: SplatPairs | None, *, grid: VoxelGrid, empty: EmptyGaussian,
                 radius_sigmas: float) -> Tensor:
    """The logits of fusion(ego, received) from a cached plan, the sums of the part it leaves fixed and the
    support pairs of the unmatched received Gaussians it refines (their geometry is fixed)."""
    _, refined, extra = fusion.refine_parts(ego, received, plan)
    sums = fixed_sums + splat(refined, grid, radius_sigmas=radius_sigmas, backend="torch")
    if unmatched_pairs is not None and extra is not None:
        sums = sums + unmatched_pairs.sums(pair_coefficients(extra, "additive"), grid)
    return finish(sums, grid, mode="additive", empty=empty)


def _cpu_state(model: nn.Module) -> dict[str, Tensor]:
    return {k: v.detach().to("cpu").clone() for k, v in model.state_dict().items()}
