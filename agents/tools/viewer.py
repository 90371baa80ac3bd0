"""Opening a run's saved Rerun recording (`vogs-cp view`)."""

from __future__ import annotations

from pathlib import Path

from vogs_cp.agents.recording import SCENE_FILE, RerunError, finish_recording, parts_dir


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
