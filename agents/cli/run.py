"""`vogs-cp run`: replay a scenario as live agents."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vogs_cp.agents.config import add_run_arguments, config_from_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_run_arguments(parser)
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--log-level", default="WARNING")


def main(args: argparse.Namespace) -> int:
    from vogs_cp.agents.launch.launcher import launch_run
    from vogs_cp.agents.launch.summary import format_summary
    from vogs_cp.agents.recording import SCENE_FILE
    from vogs_cp.agents.records import read_summary

    out = launch_run(config_from_args(args), progress=not args.quiet)
    print(format_summary(read_summary(out)))
    print(f"  outputs               {out}/frames.jsonl, {out}/summary.json")
    scene = Path(out) / SCENE_FILE
    if scene.exists():
        print(f"  recording             {scene}  (open it with: vogs-cp view {out})")
    sys.stdout.flush()
    return 0
