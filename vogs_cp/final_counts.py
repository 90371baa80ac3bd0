"""What a process of a run refused over the whole run, written as it ends: ``<out>/logs/<name>.counts.json``.

Every process also reports its counts in its Stats, but the launcher hears only those sent while it listens:
messages refused after a process's last Stats (a flood that goes on past the last frame, a forgery during
the teardown) were lost from summary.json (23 of 258 of the broker's refusals reached it). The counts are
cumulative, so the file, written last, holds them all; the launcher prefers it to the last Stats.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

log = logging.getLogger(__name__)


def counts_path(out: Path | str, name: str) -> Path:
    return Path(out) / "logs" / f"{name}.counts.json"


def write_final_counts(out: Path | str | None, name: str, *, dropped: dict, late_control: dict | None = None) -> None:
    """Write the file (atomically); a failure is logged, never raised: the process is ending."""
    if out is None:
        return
    path = counts_path(out, name)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps({"dropped": {k: int(v) for k, v in dropped.items()},
                                   "late_control": {k: int(v) for k, v in (late_control or {}).items()}}))
        tmp.replace(path)
    except OSError as exc:
        log.warning("%s: could not write its final counts to %s: %s", name, path, exc)


def read_final_counts(out: Path | str, name: str) -> dict | None:
    """{"dropped": {...}, "late_control": {...}} of a process that wrote them, else None."""
    try:
        data = json.loads(counts_path(out, name).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and isinstance(data.get("dropped"), dict) else None
