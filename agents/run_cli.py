"""`vogs-cp run`: replay a scenario as live agents."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from vogs_cp.agents.config import add_run_arguments, config_from_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_run_arguments(parser)
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--log-level", default="WARNING")


def main(args: argparse.Namespace) -> int:
    from vogs_cp.agents.launcher import launch_run
    from vogs_cp.agents.summary import format_summary

    config = config_from_args(args)
    out = launch_run(config, progress=not args.quiet)
    summary = json.loads((Path(out) / "summary.json").read_text())
    print(format_summary(summary))
    print(f"  outputs               {out}/frames.jsonl, {out}/summary.json")
    scene = Path(out) / "scene.rrd"
    if scene.exists():
        print(f"  recording             {scene}  (open it with: vogs-cp view {out})")
    sys.stdout.flush()
    return 0
