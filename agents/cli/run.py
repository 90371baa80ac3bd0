"""`vogs-cp run`: replay a scenario as live agents."""

from __future__ import annotations

import argparse
from pathlib import Path

from vogs_cp.agents.config import add_run_arguments, check_out_folder, config_from_args
from vogs_cp.cli import emit, tell

EXAMPLES = """\
examples:
  vogs-cp run --out runs/demo                                  # the embedded default scenario, learned models
  vogs-cp run --budget 15KB --codec compact --out runs/b15     # the paper's per-frame budget, a compact wire
  vogs-cp run --channel dsrc --codec compact --latency-compensation --out runs/dsrc
  vogs-cp run --data /data/OPV2V --split test --scenario 2021_08_23_21_47_19 --ego all --out runs/opv2v
  vogs-cp run --clock realtime --speed 0.5 --rerun serve --out runs/live
  vogs-cp run --config run.toml --seed 3 --out runs/seed3      # a TOML run file; flags override it
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = EXAMPLES
    add_run_arguments(parser)
    parser.add_argument("--force", action="store_true",
                        help="write into a non-empty --out that holds no previous run (only the files a run writes "
                             "are replaced)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--log-level", default="WARNING", help="logging level (default WARNING)")


def main(args: argparse.Namespace) -> int:
    config = config_from_args(args)  # a bad setting fails here, before the heavy imports below
    check_out_folder(config.out, force=args.force)
    from vogs_cp.agents.recording import check_save_target

    check_save_target(config.rerun)
    from vogs_cp.agents.launch.forked import forking, start_server

    if not config.host_prefix and forking():  # the agents' fork server imports torch and the models meanwhile
        start_server()
    from vogs_cp.agents.launch.launcher import launch_run
    from vogs_cp.agents.launch.summary import format_summary
    from vogs_cp.agents.recording import parse_rerun_spec, resolve_rerun
    from vogs_cp.agents.records import read_summary

    out = launch_run(config, say=None if args.quiet else tell)
    emit(format_summary(read_summary(out)))
    emit(f"  outputs in {out}/: {', '.join(o for o in present_outputs(out))}")
    emit("                        (README, \"What a run does\", says what each holds)")
    spec = parse_rerun_spec(resolve_rerun(config.rerun, config.out))
    if spec.mode == "save":
        if spec.path.exists():
            emit(f"  recording             {spec.path}  (open it with: vogs-cp view {spec.path})")
        else:
            emit(f"  recording             {spec.path} was not written (logs/ say why)")
    elif spec.mode in ("serve", "spawn"):
        emit(f"  recording             served at {spec.url} (127.0.0.1 only){' to the viewer it spawned' if spec.mode == 'spawn' else ''}")
    else:
        emit("  recording             none (--rerun none)")
    return 0


def present_outputs(out: Path) -> list[str]:
    from vogs_cp.agents.launch.launcher import OUTPUTS

    return [name + ("/" if (Path(out) / name).is_dir() else "") for name in OUTPUTS if (Path(out) / name).exists()]
