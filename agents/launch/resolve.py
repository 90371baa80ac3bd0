"""Resolve a RunConfig against the dataset: which scenario, which CAVs, which egos, how many frames, which models."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from vogs_cp.agents.checkpoints import choose_fallback, choose_models, resolve_device
from vogs_cp.agents.config import ConfigError, RunConfig
from vogs_cp.protocol.names import MAX_AGENTS


@dataclass(frozen=True)
class ResolvedRun:
    data_root: str
    scenario: str
    split: str
    cavs: tuple[str, ...]
    egos: tuple[str, ...]
    n_frames: int
    default_data: bool
    encoder: str  # "auto" resolved: oracle or learned
    fusion: str  # "auto" resolved: single, zero-shot or learned
    device: str = "cpu"  # "auto" resolved: cpu or cuda[:N]
    checkpoint: str | None = None  # the learned models' file, absolute (None: no learned model runs)
    warnings: tuple[str, ...] = ()  # what the resolution fell back on or clamped (the terminal and summary say it)
    capture_ns: tuple[int, ...] = ()  # simulated capture time of each frame (the scenario's: a gap spans its time)
    fallback: str | None = None  # real-time clock: the checkpoint an agent that falls behind encodes with (absolute)


def resolve_run(config: RunConfig, *, say: Callable[[str], None] | None = None) -> ResolvedRun:
    """Models and device first (no dataset needed, so a bad setting fails at once), then the scenario.
    ``say``: told what takes a while (generating the default scenario on first use)."""
    from vogs_cp.scenarios import default_scenario, open_dataset

    models = choose_models(config.encoder, config.fusion, config.checkpoint)
    fallback = choose_fallback(config.fallback, clock=config.clock, models=models, checkpoint=config.checkpoint)
    if models.anchors is not None and config.max_gaussians is not None and config.max_gaussians > models.anchors:
        raise ConfigError(f"--max-gaussians {config.max_gaussians}: the learned encoder of {models.checkpoint_name()} "
                          f"makes {models.anchors} Gaussians per frame; give at most {models.anchors} (the most opaque "
                          "are kept) or use --encoder oracle")
    device = resolve_device(config.device)
    warnings = list(models.warnings)
    default_data = config.data is None
    announce = None if say is None else (
        lambda target: say(f"generating the default scenario (once; about half a minute on 2 cores) into {target}"))
    root = Path(default_scenario(on_generate=announce)) if default_data else Path(config.data)
    if not root.exists():
        raise ConfigError(f"--data: {root} does not exist")
    dataset = open_dataset(root)
    candidates = [s for s in dataset.scenarios if config.split is None or s.split == config.split]
    if config.scenario is not None:
        candidates = [s for s in candidates if s.name == config.scenario]
    if not candidates:
        names = ", ".join(sorted({f"{s.split}/{s.name}" for s in dataset.scenarios})) or "none"
        raise ConfigError(f"--scenario/--split: no scenario {config.scenario or ''!r} in {root} (has: {names})")
    scenario = candidates[0]
    cavs = tuple(scenario.cav_ids)
    if config.cavs is not None:
        cavs = tuple(sorted(cavs, key=_id_order)[: config.cavs])
    if len(cavs) > MAX_AGENTS:
        warnings.append(f"scenario {scenario.name} has {len(cavs)} CAVs: the run takes the first {MAX_AGENTS}")
        cavs = tuple(sorted(cavs, key=_id_order)[:MAX_AGENTS])
    if config.ego is None:
        egos = (scenario.ego_id if scenario.ego_id in cavs else sorted(cavs, key=_id_order)[0],)
    elif config.ego == "all":
        egos = cavs
    else:
        egos = tuple(e.strip() for e in config.ego.split(",") if e.strip())
        unknown = [e for e in egos if e not in cavs]
        if unknown:
            raise ConfigError(f"--ego: {', '.join(unknown)} not among the CAVs of {scenario.name} ({', '.join(cavs)})")
    stray = sorted(set(config.host_prefixes()) - {*cavs, "broker"})
    if stray:
        raise ConfigError(f"--host-prefix: {', '.join(stray)} is neither a CAV of the run ({', '.join(cavs)}) nor broker")
    n_frames = len(scenario.timestamps) if config.frames is None else min(config.frames, len(scenario.timestamps))
    if config.frames is not None and config.frames > n_frames:
        warnings.append(f"--frames {config.frames}: scenario {scenario.name} has {n_frames} frames; running all {n_frames}")
    if len(cavs) < 2:
        warnings.append(f"only one CAV ({cavs[0]}) takes part: nobody to collaborate with, so collaborative equals single")
    return ResolvedRun(str(root), scenario.name, scenario.split, cavs, egos, n_frames, default_data, models.encoder,
                       models.fusion, device, models.checkpoint, tuple(warnings),
                       tuple(scenario.t_capture_ns(i) for i in range(n_frames)), fallback)


def _id_order(cav: str) -> tuple[int, int | str]:
    try:
        value = int(cav)
    except ValueError:
        return (2, cav)
    return (0, value) if value >= 0 else (1, -value)
