"""`vogs-cp view RUN_DIR`: open a run's saved Rerun recording (`<RUN_DIR>/scene.rrd`) in the viewer."""

from __future__ import annotations

import argparse
import shlex
import subprocess
from pathlib import Path

from vogs_cp.agents.recording import SCENE_FILE, rerun_env, view_command
from vogs_cp.agents.tools.viewer import resolve_recording


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "run_dir", type=Path, help=f"a run's output folder (holding {SCENE_FILE}) or an .rrd file"
    )
    parser.add_argument(
        "--print-command", action="store_true", help="print the viewer command instead of running it"
    )
    parser.add_argument(
        "--telemetry", action="store_true", help="let the Rerun viewer send its usage analytics"
    )


def main(args: argparse.Namespace) -> int:
    cmd = view_command(resolve_recording(args.run_dir))
    if args.print_command:
        print(shlex.join(cmd))
        return 0
    return subprocess.call(cmd, env=rerun_env(telemetry=args.telemetry))
