"""The run's `summary.json`: configuration, versions, and scores accumulated over the whole run."""

from __future__ import annotations

import json
import platform
from collections import Counter
from pathlib import Path

from vogs_cp.agents.config import RunConfig
from vogs_cp.agents.plan import ResolvedRun
from vogs_cp_core.metrics import OccupancyMetric

FRAME_PERIOD_S = 0.1


def _versions(version: str) -> dict[str, str]:
    import msgpack
    import numpy
    import torch
    import zenoh

    return {
        "vogs_cp": version,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": numpy.__version__,
        "msgpack": ".".join(map(str, msgpack.version)),
        "zenoh": getattr(zenoh, "__version__", "1.x"),
    }


def read_rows(out: Path) -> list[dict]:
    path = out / "frames.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def build_summary(out: Path, *, config: RunConfig, resolved: ResolvedRun, wall_s: float,
                  frames_wall_s: float | None, run_id: str,
                  departed: list[str], version: str) -> dict:
    rows = read_rows(out)
    collab, single = OccupancyMetric(), OccupancyMetric()
    egos = {}
    for path in sorted((out / "egos").glob("*.json")):
        part = json.loads(path.read_text())
        collab.merge(OccupancyMetric.from_state(part["metric_state"]["collab"]))
        single.merge(OccupancyMetric.from_state(part["metric_state"]["single"]))
        egos[part["ego"]] = {k: v for k, v in part.items() if k != "metric_state"}
    scores, scores_single = collab.compute(), single.compute()
    status = Counter(entry["status"] for row in rows for entry in row["rx"])
    reasons = Counter(entry.get("reason", "") for row in rows for entry in row["rx"] if entry["status"] == "rejected")
    lost = Counter(entry.get("reason", "loss") for row in rows for entry in row["rx"] if entry["status"] == "lost")
    messages = [entry for row in rows for entry in row["rx"] if entry.get("n_gaussians") is not None
                and entry["status"] in ("fused", "late") and "from_frame" not in entry]
    n_frames = len({row["frame"] for row in rows})
    return {
        "run_id": run_id,
        "config": config.to_json(),
        "resolved": {"data": resolved.data_root, "scenario": resolved.scenario, "split": resolved.split,
                     "cavs": list(resolved.cavs), "egos": list(resolved.egos), "frames": resolved.n_frames,
                     "default_data": resolved.default_data, "encoder": resolved.encoder,
                     "fusion": resolved.fusion},
        "versions": _versions(version),
        "seed": config.seed,
        "encoder": resolved.encoder,
        "fusion": resolved.fusion,
        "vision_only": resolved.encoder == "learned",
        "frames": n_frames,
        "rows": len(rows),
        "iou": scores["iou"],
        "miou": scores["miou"],
        "iou_single": scores_single["iou"],
        "miou_single": scores_single["miou"],
        "per_class": {str(k): v for k, v in scores["per_class"].items()},
        "per_class_single": {str(k): v for k, v in scores_single["per_class"].items()},
        "bev": scores.get("bev"),
        "absent_classes": scores.get("absent"),
        "mean_bytes_per_message": (sum(m["bytes"] for m in messages) / len(messages)) if messages else 0.0,
        "mean_gaussians_per_message": (sum(m["n_gaussians"] for m in messages) / len(messages)) if messages else 0.0,
        "packets_by_status": {s: int(status.get(s, 0)) for s in ("fused", "late", "lost", "rejected", "out_of_range")},
        "rejected_by_reason": dict(reasons),
        "lost_by_reason": dict(lost),
        "departed_agents": departed,
        "egos": egos,
        "wall_s": round(wall_s, 3),
        "frames_wall_s": None if frames_wall_s is None else round(frames_wall_s, 3),
        # simulated seconds per wall second over the frames themselves (start-up of the processes excluded)
        "realtime_factor": round(n_frames * FRAME_PERIOD_S / frames_wall_s, 4) if frames_wall_s else None,
    }


def format_summary(summary: dict) -> str:
    """The table `vogs-cp run` prints at the end."""

    def pct(value) -> str:
        return "  n/a" if value is None else f"{value:6.2f}"

    status = summary["packets_by_status"]
    lines = [
        f"run {summary['run_id']}: {summary['frames']} frames, scenario {summary['resolved']['scenario']}, "
        f"egos {', '.join(summary['resolved']['egos'])}, encoder {summary['encoder']}, fusion {summary['fusion']}"
        + ("" if summary["vision_only"] else " (oracle: LiDAR-fitted upper bound, not vision-only)"),
        f"  mean per message       {summary['mean_bytes_per_message'] / 1e6:8.4f} MB, "
        f"{summary['mean_gaussians_per_message']:.0f} Gaussians",
        "                          IoU    mIoU",
        f"  single                {pct(summary['iou_single'])}  {pct(summary['miou_single'])}",
        f"  collaborative         {pct(summary['iou'])}  {pct(summary['miou'])}",
        "  packets               " + ", ".join(f"{k} {v}" for k, v in status.items()),
        f"  real-time factor      {summary['realtime_factor']}  ({summary['frames_wall_s']} s for the frames, "
        f"{summary['wall_s']:.1f} s in all)",
    ]
    if summary.get("departed_agents"):
        lines.append(f"  agents that left      {', '.join(summary['departed_agents'])}")
    return "\n".join(lines)
