"""`vogs-cp sweep`: a grid of virtual-clock runs over budgets, codecs, Gaussians, channels and pose noise."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from vogs_cp.agents.config import RunConfig, load_run_file
from vogs_cp.agents.tools.sweep import AXES, SweepError, default_jobs, parse_axis
from vogs_cp.cli import emit

EXAMPLES = """\
examples:
  vogs-cp sweep --out runs/budget --budgets 6KB,12KB,24KB,none --codecs compact --frames 10
  vogs-cp sweep --out runs/select --budgets 12KB --selections lacks-rare-size,lacks-rare,confidence --codecs compact
  vogs-cp sweep --out runs/latency --latencies 0,50,100,150 --frames 8
  vogs-cp sweep --out runs/pose --pose-noise 0,0.2,0.5,1.0 --frames 8
  vogs-cp sweep --out runs/test --data data/synth --scenarios town_s29_test_00,town_s29_test_01 --budgets 15KB,none
(an interrupted sweep resumes: run the same command again)
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    # `--budget` must not silently mean `--budgets`, nor `--latency` mean `--latencies`.
    parser.allow_abbrev = False
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = EXAMPLES
    parser.add_argument("--out", required=True, help="sweep folder: points/<slug>/, logs/, sweep.csv, sweep.md, *.png")
    for axis in AXES:
        parser.add_argument(axis.flag, dest=f"axis_{axis.name}", default=None, metavar="LIST", help=axis.help)
    parser.add_argument("--frames", default=None, help="frames per run (default: every frame of the scenario)")
    parser.add_argument("--seed", default=None, help="seed of every run (default 0)")
    parser.add_argument("--data", default=None, help="dataset root (default: the embedded synthetic town)")
    parser.add_argument("--config", default=None,
                        help="TOML run file with the base settings of every point (as for `vogs-cp run`)")
    parser.add_argument("--jobs", default=None,
                        help=f"runs at a time (default: half the cores, here {default_jobs()})")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--log-level", default="WARNING")


def _whole(text: str | None, flag: str, *, minimum: int) -> int | None:
    if text is None:
        return None
    try:
        value = int(text)
    except ValueError:
        raise SweepError(f"{flag}: {text!r} is not a whole number") from None
    if value < minimum:
        raise SweepError(f"{flag} must be at least {minimum}, got {value}")
    return value


def base_config(args: argparse.Namespace) -> RunConfig:
    """The run file's settings, then --frames, --seed and --data over them."""
    values = load_run_file(args.config) if args.config else {}
    frames = _whole(args.frames, "--frames", minimum=1)
    seed = _whole(args.seed, "--seed", minimum=0)
    for name, value in (("frames", frames), ("seed", seed), ("data", args.data)):
        if value is not None:
            values[name] = value
    return replace(RunConfig(), **values)


def sweep_axes(args: argparse.Namespace) -> dict[str, tuple]:
    return {axis.name: parse_axis(axis.name, text) for axis in AXES
            if (text := getattr(args, f"axis_{axis.name}")) is not None}


def _check_agents(base: RunConfig, axes: dict[str, tuple]) -> None:
    """Resolve the scenario once (generating the default one here, not in J runs at once), and refuse what
    no point could run: more agents than the scenario has, more Gaussians than the learned encoder makes."""
    from vogs_cp.agents.checkpoints import choose_models
    from vogs_cp.agents.launch.resolve import resolve_run

    anchors = choose_models(base.encoder, base.fusion, base.checkpoint).anchors
    too_many_g = [n for n in axes.get("gaussians", ()) if anchors is not None and n > anchors]
    if too_many_g:
        raise SweepError(f"--gaussians: {', '.join(map(str, too_many_g))} is more than the {anchors} Gaussians the "
                         "learned encoder of the checkpoint makes per frame (fewer keep the most opaque)")
    resolved = resolve_run(replace(base, cavs=None))
    available = len(resolved.cavs)
    too_many = [n for n in axes.get("agents", ()) if n > available]
    if too_many:
        raise SweepError(f"--agents: {', '.join(map(str, too_many))} is more than the {available} CAVs of "
                         f"scenario {resolved.scenario}")


def _command_line(args: argparse.Namespace) -> str:
    """The sweep's own flags as a user would retype them (the output folder left out)."""
    parts = ["vogs-cp sweep"]
    for axis in AXES:
        if (text := getattr(args, f"axis_{axis.name}")) is not None:
            parts.append(f"{axis.flag} {text}")
    for flag in ("frames", "seed", "data", "config"):
        if (value := getattr(args, flag)) is not None:
            parts.append(f"--{flag} {value}")
    return " ".join(parts)


def main(args: argparse.Namespace) -> int:
    from tqdm.contrib.logging import logging_redirect_tqdm

    from vogs_cp.agents.tools.report import write_report
    from vogs_cp.agents.tools.sweep import expand_grid, run_sweep

    axes = sweep_axes(args)
    jobs = _whole(args.jobs, "--jobs", minimum=1)
    base = base_config(args)
    _check_agents(base, axes)
    out = Path(args.out)
    points = expand_grid(base, axes, out=out)
    out.mkdir(parents=True, exist_ok=True)
    with logging_redirect_tqdm():
        outcomes = run_sweep(points, out=out, jobs=jobs, progress=not args.quiet)
    files = write_report(outcomes, out=out, axes=axes, command=_command_line(args))
    counts = {status: sum(o.status == status for o in outcomes) for status in ("ran", "reused", "failed")}
    emit(f"sweep of {len(points)} points: {counts['ran']} ran, {counts['reused']} reused, {counts['failed']} failed")
    emit((out / "sweep.md").read_text(), end="")
    for outcome in outcomes:
        if outcome.status == "failed":
            emit(f"  failed: {outcome.point.slug} (exit code {outcome.returncode}); log {outcome.log_path}")
    emit("  outputs: " + ", ".join(str(f) for f in files))
    return 1 if counts["failed"] else 0
