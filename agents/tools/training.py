"""Training of the vision encoder (--stage single) and the cross-agent fusion (--stage collab).

Checkpoints are read and written through ``agents.checkpoints`` (format in its docstring). The
optimiser state for ``--resume`` lives beside a checkpoint in ``<out>.state.pt`` and is not shipped.
"""

from __future__ import annotations

import copy
import logging
import math
import random
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from vogs_cp.agents.checkpoints import (
    CHECKPOINT_FORMAT,
    encoder_from_checkpoint,
    fusion_kwargs,
    load_checkpoint,
    save_checkpoint,
    splat_radius,
)
from vogs_cp.errors import VogsCpError
from vogs_cp_core import Gaussians, VoxelGrid, cull_to_roi, relative_transform, transform_gaussians
from vogs_cp_core.encoder import EncoderConfig, GaussianEncoder
from vogs_cp_core.fusion import CrossAgentFusion, fuse_variant
from vogs_cp_core.losses import occupancy_loss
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

STAGES = ("single", "collab")
COLLAB_FUSIONS = ("learned", "naive")


# --------------------------------------------------------------------------- data


@dataclass(frozen=True)
class CavSample:
    """One CAV at one timestamp, ready for the encoder."""

    cav_id: str
    images: Tensor  # [4, 3, H, W] uint8
    lidar_to_image: Tensor  # [4, 4, 4] float32, pixels of these images
    lidar_to_world: Tensor  # [4, 4] float64


@dataclass(frozen=True)
class EgoSample:
    """One ego frame: its own cameras, the in-range neighbours' cameras, and both ground truths."""

    key: str  # scenario/cav/timestamp
    ego: CavSample
    others: tuple[CavSample, ...]
    gt_ego: Tensor  # [X, Y, Z] uint8
    gt_collab: Tensor  # [X, Y, Z] uint8


def _cav_sample(scenario, cav: str, ts: str, image_size: tuple[int, int]) -> CavSample:
    from vogs_cp.scenarios.dataset import load_frame

    frame = load_frame(scenario, cav, ts, images=True, image_size=tuple(image_size))
    images = np.stack([cam.image for cam in frame.cameras])  # [4, H, W, 3]
    return CavSample(
        cav_id=cav,
        images=torch.from_numpy(images).permute(0, 3, 1, 2).contiguous(),
        lidar_to_image=torch.stack([cam.lidar_to_image for cam in frame.cameras]).float(),
        lidar_to_world=frame.lidar_to_world,
    )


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
    """Every (scenario, ego, timestamp) of a split, in memory. egos: "all" CAVs take the ego role in turn
    (training), or "dataset" (only each scenario's own ego, as OPV2V evaluates); gt_mode: the ground
    truth's "surface" or "observed" space (scenarios.gt)."""
    from vogs_cp.scenarios.dataset import open_dataset
    from vogs_cp.scenarios.gt import cavs_in_range, collaborative_gt, ego_gt

    dataset = open_dataset(data)
    scenarios = [s for s in dataset.scenarios if s.split == split]
    if not scenarios:
        raise VogsCpError(f"{data}: no scenario in split {split!r} (splits: {', '.join(dataset.splits) or 'none'})")
    jobs = []
    for sc in scenarios:
        ego_ids = sc.cav_ids if egos == "all" else (sc.ego_id,)
        for ts in sc.timestamps:
            jobs.extend((sc, ego, ts) for ego in ego_ids)
    if max_frames is not None and len(jobs) > max_frames:
        keep = np.linspace(0, len(jobs) - 1, max_frames).round().astype(int)
        jobs = [jobs[i] for i in keep]
    cache: dict[tuple[str, str, str], CavSample] = {}

    def cav(sc, c: str, ts: str) -> CavSample:
        key = (sc.id, c, ts)
        if key not in cache:
            cache[key] = _cav_sample(sc, c, ts, image_size)
        return cache[key]

    samples = []
    for sc, ego, ts in _progress(jobs, desc=f"load {split}"):
        others = tuple(cav(sc, c, ts) for c in cavs_in_range(sc, ego, ts) if c != ego)
        samples.append(
            EgoSample(
                key=f"{sc.id}/{ego}/{ts}",
                ego=cav(sc, ego, ts),
                others=others,
                gt_ego=ego_gt(sc, ego, ts, grid, mode=gt_mode),
                gt_collab=collaborative_gt(sc, ego, ts, grid, mode=gt_mode),
            )
        )
    return samples


def _progress(items, *, desc: str):
    from tqdm import tqdm

    return tqdm(items, desc=desc, dynamic_ncols=True, leave=False)


def encode(model: GaussianEncoder, cavs: Sequence[CavSample], device: torch.device) -> list[Gaussians]:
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


# --------------------------------------------------------------------------- training


@dataclass(frozen=True)
class TrainConfig:
    stage: str
    data: str
    out: str
    fusion: str = "learned"
    init: str | None = None
    steps: int = 1000
    lr: float = 1e-3
    weight_decay: float = 0.01
    warmup: int = 50
    clip: float = 35.0
    accum: int = 1
    batch: int = 1
    num_gaussians: int | None = None  # None: 6400 from scratch, the checkpoint's with --init (fewer: _pruned)
    image_size: tuple[int, int] = (192, 144)
    radius_sigmas: float = 3.0
    max_frames: int | None = None
    seed: int = 0
    device: str = "cpu"
    checkpoint_every: int = 100
    time_limit_s: float | None = None
    encoder_overrides: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["image_size"] = list(self.image_size)
        return d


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


def _state_path(out: Path) -> Path:
    return out.with_name(out.name + ".state.pt")


def _cycle(n: int, seed: int, start: int) -> Iterator[int]:
    """Sample indices, a fresh shuffle each epoch; skip the first `start` draws (resume)."""
    rng = random.Random(seed)
    drawn = 0
    while True:
        order = list(range(n))
        rng.shuffle(order)
        for i in order:
            if drawn >= start:
                yield i
            drawn += 1


def train(cfg: TrainConfig, *, resume: bool = False) -> dict:
    """Run one stage; writes cfg.out (and its .state.pt) and returns the checkpoint dict."""
    if cfg.stage not in STAGES:
        raise VogsCpError(f"--stage must be one of {STAGES}, got {cfg.stage!r}")
    if cfg.stage == "collab" and cfg.fusion not in COLLAB_FUSIONS:
        raise VogsCpError(f"--fusion must be one of {COLLAB_FUSIONS}, got {cfg.fusion!r}")
    torch.manual_seed(cfg.seed)
    device = torch.device(cfg.device)
    out = Path(cfg.out)
    grid = VoxelGrid()
    state = None
    if resume:
        if not _state_path(out).is_file():
            raise VogsCpError(f"--resume: no training state at {_state_path(out)}")
        state = torch.load(_state_path(out), map_location="cpu", weights_only=True)
        base = load_checkpoint(out)
    elif cfg.stage == "collab":
        if cfg.init is None:
            raise VogsCpError("--stage collab starts from the single-agent checkpoint: pass --init CKPT")
        base = load_checkpoint(cfg.init)
    else:  # single: from scratch, or fine-tuning the encoder of --init (on new data, with a fresh schedule)
        base = load_checkpoint(cfg.init) if cfg.init is not None else None
    if cfg.stage == "single":
        return _train_single(cfg, base=base, state=state, grid=grid, device=device)
    return _train_collab(cfg, base=base, state=state, grid=grid, device=device)


def _log_stage(ckpt: dict, cfg: TrainConfig, metrics: dict) -> None:
    name = cfg.stage if cfg.stage == "single" else f"collab-{cfg.fusion}"
    if cfg.stage == "single" and cfg.init is not None:
        name = "single-finetune"  # the run --init came from keeps its own entry
    ckpt.setdefault("history", {})[name] = {"config": cfg.to_dict(), "metrics": metrics}


def _run_loop(cfg: TrainConfig, trainer: Trainer, n: int, micro_loss, save) -> dict:
    """The shared loop: progress bar with the loss, periodic checkpoints, optional time limit."""
    from tqdm import tqdm

    order = _cycle(n, cfg.seed, trainer.step * cfg.accum * cfg.batch)
    losses: list[float] = []
    t0 = time.monotonic()
    bar = tqdm(total=cfg.steps, initial=trainer.step, desc=f"train {cfg.stage}", dynamic_ncols=True)
    while trainer.step < cfg.steps:
        batches = ([next(order) for _ in range(cfg.batch)] for _ in range(cfg.accum))
        fraction = (time.monotonic() - t0) / cfg.time_limit_s if cfg.time_limit_s else 0.0
        loss, norm = trainer.update((micro_loss(b) / cfg.accum for b in batches), time_fraction=fraction)
        losses.append(loss)
        bar.update(1)
        bar.set_postfix(loss=f"{loss:.3f}", avg=f"{np.mean(losses[-50:]):.3f}", lr=f"{trainer.lr:.2e}")
        elapsed = time.monotonic() - t0
        out_of_time = cfg.time_limit_s is not None and elapsed > cfg.time_limit_s
        if trainer.step % cfg.checkpoint_every == 0 or trainer.step == cfg.steps or out_of_time:
            save(_metrics(losses, trainer, elapsed))
        if out_of_time:
            log.info("time limit of %.0f s reached at step %d", cfg.time_limit_s, trainer.step)
            break
    bar.close()
    return _metrics(losses, trainer, time.monotonic() - t0)


def _metrics(losses: list[float], trainer: Trainer, elapsed: float) -> dict:
    first = float(np.mean(losses[:20])) if losses else None
    last = float(np.mean(losses[-50:])) if losses else None
    return {"steps": trainer.step, "loss_first20": first, "loss_last50": last, "wall_s": round(elapsed, 1)}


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


def _pruned(enc_cfg: EncoderConfig, weights: dict, num_gaussians: int | None, samples: Sequence[EgoSample], *,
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
    with torch.no_grad():
        for s in _progress(samples, desc="rank anchors"):
            g = encode(model, [s.ego], torch.device("cpu"))[0]
            flips += label_flips(g, grid, empty=empty, gt=s.gt_ego, radius_sigmas=radius_sigmas)
    order = torch.argsort(-flips, stable=True)  # most labels decided first
    keep = torch.sort(order[:num_gaussians]).values
    log.info("keeping the %d of the %d anchors of %s that decide the most voxel labels on %d training frames "
             "(%.1f %% of the label flips)", num_gaussians, enc_cfg.num_gaussians, source, len(samples),
             100.0 * float(flips[keep].sum() / flips.sum().clamp(min=1.0)))
    kept = {k: (v.index_select(0, keep) if k in ANCHOR_PARAMETERS else v) for k, v in weights.items()}
    return replace(enc_cfg, num_gaussians=num_gaussians), kept


def _train_single(cfg: TrainConfig, *, base: dict | None, state: dict | None, grid: VoxelGrid, device) -> dict:
    weights = None
    if base is not None:
        enc_cfg, weights = _truncated(EncoderConfig.from_dict(base["encoder_config"]), base["encoder"],
                                      cfg.encoder_overrides.get("num_blocks"), source=cfg.init)
    else:
        enc_cfg = EncoderConfig(num_gaussians=cfg.num_gaussians or EncoderConfig.num_gaussians,
                                image_size=tuple(cfg.image_size), **cfg.encoder_overrides)
    samples = load_samples(cfg.data, split="train", image_size=enc_cfg.image_size, grid=grid, max_frames=cfg.max_frames)
    if weights is not None and state is None:  # (a resumed run's checkpoint has its anchors already)
        enc_cfg, weights = _pruned(enc_cfg, weights, cfg.num_gaussians, samples, grid=grid,
                                   radius_sigmas=cfg.radius_sigmas, source=cfg.init)
    model = GaussianEncoder(enc_cfg)
    if weights is not None:
        model.load_state_dict(weights)
    model.to(device).train()
    log.info("single stage: %d training frames, %d Gaussians, %d parameters", len(samples),
             enc_cfg.num_gaussians, sum(p.numel() for p in model.parameters()))
    trainer = Trainer(list(model.parameters()), cfg)
    if state is not None:
        trainer.load_state(state)
    empty = EmptyGaussian(weight=model.empty_weight)

    def micro_loss(batch: list[int]) -> Tensor:
        items = [samples[i] for i in batch]
        gs = encode(model, [s.ego for s in items], device)
        return sum(
            occupancy_loss(splat(g, grid, empty=empty, radius_sigmas=cfg.radius_sigmas, backend="torch"),
                           s.gt_ego.to(device))
            for g, s in zip(gs, items)
        ) / len(items)

    ckpt = {
        "format": CHECKPOINT_FORMAT,
        "encoder_config": enc_cfg.to_dict(),
        "splat": {"radius_sigmas": cfg.radius_sigmas},
        # the collab entries of a base belong to its fusion, which this checkpoint does not carry
        "history": {k: v for k, v in base.get("history", {}).items() if k.startswith("single")} if base else {},
    }

    def save(metrics: dict) -> None:
        ckpt["encoder"] = _cpu_state(model)
        _log_stage(ckpt, cfg, metrics)
        save_checkpoint(cfg.out, ckpt)
        save_checkpoint(_state_path(Path(cfg.out)), trainer.state())

    metrics = _run_loop(cfg, trainer, len(samples), micro_loss, save)
    log.info("single stage done: %s", metrics)
    return ckpt


def _train_collab(cfg: TrainConfig, *, base: dict, state: dict | None, grid: VoxelGrid, device) -> dict:
    enc_cfg = EncoderConfig.from_dict(base["encoder_config"])
    samples = load_samples(cfg.data, split="train", image_size=enc_cfg.image_size, grid=grid, max_frames=cfg.max_frames)
    samples = [s for s in samples if s.others]
    if not samples:
        raise VogsCpError(f"{cfg.data}: no training frame has a neighbour in range; the collab stage needs some")
    ckpt = copy.copy(base)
    ckpt["history"] = dict(base.get("history", {}))
    radius_sigmas = splat_radius(base)
    if cfg.fusion == "learned":
        model, micro_loss = _learned_fusion_setup(cfg, base, samples, grid, device, radius_sigmas)
        key = "fusion"
    else:
        model, micro_loss = _naive_setup(cfg, base, samples, grid, device, radius_sigmas)
        key = "naive_encoder"
    trainer = Trainer(list(model.parameters()), cfg)
    if state is not None:
        trainer.load_state(state)

    def save(metrics: dict) -> None:
        ckpt[key] = _cpu_state(model)
        if key == "fusion":
            ckpt["fusion_config"] = model.config()
        _log_stage(ckpt, cfg, metrics)
        save_checkpoint(cfg.out, ckpt)
        save_checkpoint(_state_path(Path(cfg.out)), trainer.state())

    metrics = _run_loop(cfg, trainer, len(samples), micro_loss, save)
    log.info("collab stage (%s) done: %s", cfg.fusion, metrics)
    return ckpt


def _learned_fusion_setup(cfg, base, samples, grid, device, radius_sigmas):
    """The encoder stays frozen at its single-agent weights: its Gaussians are computed once, and so is
    everything the fusion does not change. Which Gaussians the module touches depends on the means alone
    (``CrossAgentFusion.plan``), so each frame's plan and the additive splat sums of its fixed part (the
    ego Gaussians without a neighbour, and the unmatched received ones unless the module refines them)
    are cached; a step splats only what the module outputs. The loss is the same as splatting the fused
    set whole (tested)."""
    encoder = encoder_from_checkpoint(base).to(device)
    empty = EmptyGaussian(weight=float(encoder.empty_weight.detach()))
    fusion = CrossAgentFusion()
    if "fusion" in base and "fusion_config" in base:
        fusion = CrossAgentFusion(**fusion_kwargs(base["fusion_config"]))
        fusion.load_state_dict(base["fusion"])
    fusion.to(device).train()
    per_cav: dict[int, Gaussians] = {}  # one forward per CAV frame, shared by the samples that hold it
    cached = []
    with torch.no_grad():
        for s in _progress(samples, desc="encode"):
            todo = [c for c in (s.ego, *s.others) if id(c) not in per_cav]
            if todo:
                per_cav.update(zip((id(c) for c in todo), encode(encoder, todo, device)))
            ego = per_cav[id(s.ego)]
            received = Gaussians.cat(received_in_ego_frame([per_cav[id(c)] for c in s.others], s.others, s.ego, grid))
            cached.append(cache_fusion_frame(fusion, ego, received, grid, radius_sigmas))

    def micro_loss(batch: list[int]) -> Tensor:
        total = 0.0
        for i in batch:
            logits = fused_logits(fusion, *cached[i], grid=grid, empty=empty, radius_sigmas=radius_sigmas)
            total = total + occupancy_loss(logits, samples[i].gt_collab.to(device))
        return total / len(batch)

    return fusion, micro_loss


def cache_fusion_frame(fusion: CrossAgentFusion, ego: Gaussians, received: Gaussians, grid: VoxelGrid,
                  radius_sigmas: float) -> tuple:
    """(ego, received, plan, fixed sums [X, Y, Z, 13], support pairs of the refined unmatched received
    Gaussians or None) of one training frame; see fused_logits."""
    plan = fusion.plan(ego, received)
    fixed = [ego[~plan.changed]]
    pairs = None
    if fusion.keep_unmatched and fusion.refine_unmatched:  # geometry kept: their sums are linear in a c
        pairs = support_pairs(received[~plan.matched], grid, radius_sigmas=radius_sigmas)
    elif fusion.keep_unmatched:
        fixed.append(received[~plan.matched])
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


def _naive_setup(cfg, base, samples, grid, device, radius_sigmas):
    """Stacking trained end to end: a copy of the single-agent encoder fine-tuned on the stacked scene."""
    key = "naive_encoder" if "naive_encoder" in base else "encoder"
    model = GaussianEncoder(EncoderConfig.from_dict(base["encoder_config"]))
    model.load_state_dict(base[key])
    model.to(device).train()
    empty = EmptyGaussian(weight=model.empty_weight)

    def micro_loss(batch: list[int]) -> Tensor:
        total = 0.0
        for i in batch:
            s = samples[i]
            gs = encode(model, [s.ego, *s.others], device)
            stacked = fuse_variant("naive", gs[0], received_in_ego_frame(gs[1:], s.others, s.ego, grid))
            logits = splat(stacked, grid, empty=empty, radius_sigmas=radius_sigmas, backend="torch")
            total = total + occupancy_loss(logits, s.gt_collab.to(device))
        return total / len(batch)

    return model, micro_loss


def _cpu_state(model: nn.Module) -> dict[str, Tensor]:
    return {k: v.detach().to("cpu").clone() for k, v in model.state_dict().items()}
