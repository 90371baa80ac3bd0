"""`vogs-cp view RUN_DIR`: open a run's saved Rerun recording (`<RUN_DIR>/scene.rrd`) in the viewer."""

from __future__ import annotations

import argparse
import shlex
import subprocess
from pathlib import Path

from vogs_cp.agents.viz import RerunError, finish_recording, parts_dir, rerun_env, view_command

SCENE_FILE = "scene.rrd"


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


def resolve_recording(run_dir: Path) -> Path:
    """The .rrd to open: RUN_DIR itself when it is an .rrd file, else RUN_DIR/scene.rrd.

    A run that was stopped before merging its per-process parts is merged here first.
    """
    path = run_dir if run_dir.suffix == ".rrd" else run_dir / SCENE_FILE
    if not path.is_file() and parts_dir(path).is_dir():
        finish_recording(path)
    if not path.is_file():
        raise RerunError(
            f"no Rerun recording at {path} (run `vogs-cp run` with --rerun save:... or the default)"
        )
    return path


def main(args: argparse.Namespace) -> int:
    cmd = view_command(resolve_recording(args.run_dir))
    if args.print_command:
        print(shlex.join(cmd))
        return 0
    return subprocess.call(cmd, env=rerun_env(telemetry=args.telemetry))
