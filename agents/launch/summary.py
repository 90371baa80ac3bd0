"""The run's summary: its configuration, versions, and scores accumulated over every ego, and the table
`vogs-cp run` prints at the end."""

from __future__ import annotations

import os
import platform
from collections import Counter
from pathlib import Path

from vogs_cp import __version__
from vogs_cp.agents.config import RunConfig
from vogs_cp.agents.launch.cputime import machine
from vogs_cp.agents.launch.resolve import ResolvedRun
from vogs_cp.agents.records import (
    FrameStatus,
    RunSummary,
    RxTotals,
    Scores,
    read_ego_parts,
    read_rows,
    read_skipped_inputs,
    read_tx,
    skipped_inputs_by_file,
)
from vogs_cp.protocol.names import VIRTUAL
from vogs_cp.scenarios import FRAME_PERIOD_NS
from vogs_cp_core.metrics import OccupancyMetric

VERSIONED = {"torch": "torch", "numpy": "numpy", "numba": "numba", "msgpack": "msgpack", "zenoh": "eclipse-zenoh",
             "rerun": "rerun-sdk", "cryptography": "cryptography"}


def versions() -> dict[str, str]:
    """The installed versions of what a run depends on, exactly (the distributions' metadata)."""
    from importlib import metadata

    out = {"vogs_cp": __version__, "code": code_version(), "python": platform.python_version()}
    for name, distribution in VERSIONED.items():
        try:
            out[name] = metadata.version(distribution)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def code_version() -> str:
    """The git commit of the source tree the run's code came from ("-dirty" with uncommitted changes), or the
    package version where the code is not a git checkout (an installed wheel)."""
    import subprocess

    source = Path(__file__).resolve().parents[2]
    try:
        commit = subprocess.run(["git", "-C", str(source), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(source), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return __version__
    return f"{commit}-dirty" if dirty else commit


def file_sha256(path: str | None) -> str | None:
    """The sha256 of a file (the run's checkpoint), None without one or when it cannot be read."""
    import hashlib

    if path is None:
        return None
    digest = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                digest.update(block)
    except OSError:
        return None
    return digest.hexdigest()


def outcome_warnings(packets: dict[str, int], config: RunConfig) -> list[str]:
    """A warning, with its likely cause and a fix to try, when no packet of the run was fused at all."""
    sent = {k: v for k, v in packets.items() if k in ("fused", "late", "lost", "rejected") and v}
    if not sent or sent.get("fused"):
        return []
    worst = max(sent, key=sent.get)
    what = ("every packet was " + worst) if len(sent) == 1 else "no packet was fused"
    counts = ", ".join(f"{k} {v}" for k, v in sent.items())
    if worst == "late":
        return [f"{what} ({counts}): past the {config.deadline_ms:g} ms fusion deadline, so collaborative = single. "
                "The channel's rate and latency set the delivery time (an f32 message of 0.2 MB takes about 280 ms "
                "at --channel dsrc's 6 Mbit/s); try --codec compact (8x smaller), a --budget, a faster --channel, "
                "a longer --deadline or --latency-compensation"]
    if worst == "lost":
        return [f"{what} ({counts}): collaborative = single; see summary.json's lost_by_reason (--loss, --range "
                "and --queue-age set the channel's losses)"]
    return [f"{what} ({counts}): collaborative = single; see summary.json's rejected_by_reason (the ego refused "
            "them: signatures, their frame or their ROI)"]


def build_summary(out: Path, *, config: RunConfig, resolved: ResolvedRun, wall_s: float,
                  frames_wall_s: float | None, run_id: str, departed: list[str], rejoined: list[dict] | None = None,
                  reason: str | None = None, dropped: dict[str, dict[str, int]] | None = None,
                  cpu_ms_per_frame: dict[str, float] | None = None) -> RunSummary:
    """``reason``: why the run stopped before its last frame (None: it finished; ``complete`` is true)."""
    """The egos' parts merged exactly (metric states), the packets of every row (``RxTotals``)."""
    rows = read_rows(out)
    totals = RxTotals.of_rows(rows)
    parts = read_ego_parts(out)
    collab, single = OccupancyMetric(), OccupancyMetric()
    for part in parts:
        collab.merge(OccupancyMetric.from_state(part.metric_state["collab"]))
        single.merge(OccupancyMetric.from_state(part.metric_state["single"]))
    scores, scores_single = Scores.of(collab.compute()), Scores.of(single.compute())
    n_frames = len({row.frame for row in rows})
    ran = {(row.encoder, row.fusion, row.vision_only) for row in rows if row.status == FrameStatus.SCORED}
    # as the egos ran them; what the launcher resolved when no frame was scored (or, if they differ, "mixed")
    encoder, fusion, vision_only = ran.pop() if len(ran) == 1 else (
        (resolved.encoder, resolved.fusion, resolved.encoder == "learned") if not ran else ("mixed", "mixed", False))
    skipped: dict[str, set[int]] = {}
    for row in rows:
        if row.status == FrameStatus.SKIPPED:
            skipped.setdefault(row.ego, set()).add(row.frame)
    fallback: dict[str, set[int]] = {}
    for row in rows:
        if row.fallback:
            fallback.setdefault(row.ego, set()).add(row.frame)
    for tx in read_tx(out):
        if tx.status == "skipped":
            skipped.setdefault(tx.sender, set()).add(tx.frame)
        elif tx.fallback:
            fallback.setdefault(tx.sender, set()).add(tx.frame)
    return RunSummary(
        **RunSummary.fields_of(scores, scores_single, totals),
        run_id=run_id, config=config.to_json(), resolved=_resolved_json(resolved, config), versions=versions(),
        seed=config.seed, encoder=encoder, fusion=fusion, vision_only=vision_only,
        frames=n_frames, rows=len(rows), departed_agents=list(departed), rejoined_agents=list(rejoined or ()) or None,
        skipped_frames={agent: len(frames) for agent, frames in sorted(skipped.items())},
        device=resolved.device, warnings=[*resolved.warnings, *outcome_warnings(totals.packets_by_status, config)],
        egos={part.ego: part.public_json() for part in parts}, wall_s=round(wall_s, 3),
        complete=reason is None, reason=reason, dropped_by_process=dropped or {},
        dropped_by_reason=dict(sum((Counter(d) for d in (dropped or {}).values()), Counter())),
        frames_wall_s=None if frames_wall_s is None else round(frames_wall_s, 3),
        realtime_factor=round(_simulated_s(rows, n_frames) / frames_wall_s, 4) if frames_wall_s else None,
        cpu_ms_per_frame=cpu_ms_per_frame, machine=machine(),
        skipped_inputs=skipped_inputs_by_file(read_skipped_inputs(out)),
        fallback_frames=None if resolved.fallback is None else {a: len(f) for a, f in sorted(fallback.items())},
    )


def _simulated_s(rows: list, n_frames: int) -> float:
    """The simulated time the run's frames span: to the last frame's capture plus one period (a gap in the
    recording counts its real time), n_frames periods without rows."""
    last = max((row.t_capture_ns for row in rows), default=None)
    span_ns = n_frames * FRAME_PERIOD_NS if last is None else last - min(r.t_capture_ns for r in rows) + FRAME_PERIOD_NS
    return span_ns / 1e9


def _resolved_json(resolved: ResolvedRun, config: RunConfig) -> dict:
    return {"codec": config.codec_spec.record(), "data": resolved.data_root, "scenario": resolved.scenario, "split": resolved.split,
            "cavs": list(resolved.cavs), "egos": list(resolved.egos), "frames": resolved.n_frames,
            "default_data": resolved.default_data, "encoder": resolved.encoder, "fusion": resolved.fusion,
            "device": resolved.device, "checkpoint": resolved.checkpoint,
            "checkpoint_sha256": file_sha256(resolved.checkpoint), "fallback": resolved.fallback}


def _cpu_budget(m: dict | None) -> str:
    """What the cores give a frame: "2 cores of AMD EPYC (AVX2) give 2 x 100 ms per frame" ("2 cores here"
    when the summary does not name the CPU)."""
    cores = (m or {}).get("cores") or os.cpu_count() or 1
    where = f"of {m['cpu']}" + (f" ({m['vector']})" if m.get("vector") else "") if m else "here"
    return f"{cores} cores {where} give {cores} x {FRAME_PERIOD_NS / 1e6:.0f} ms per frame"


def _per_class_lines(s: RunSummary, per_line: int = 4) -> list[str]:
    """IoU per class, collaborative / single, four classes a line."""
    def cell(v) -> str:
        return " n/a" if v is None else f"{v:4.1f}"

    names = list(s.per_class)
    cells = [f"{n} {cell(s.per_class[n])}/{cell(s.per_class_single.get(n))}" for n in names]
    rows = [", ".join(cells[i:i + per_line]) for i in range(0, len(cells), per_line)]
    return [f"  {'per class IoU' if i == 0 else '':<22}{row}" for i, row in enumerate(rows)]


def format_summary(summary: RunSummary) -> str:
    """The table `vogs-cp run` prints at the end."""

    def pct(value) -> str:
        return "  n/a" if value is None else f"{value:6.2f}"

    s = summary
    alone = len(s.resolved.get("cavs", ())) < 2
    c = s.config
    lines = [
        f"run {s.run_id}: {s.frames} frames, scenario {s.resolved['scenario']}, egos {', '.join(s.resolved['egos'])}, "
        f"encoder {s.encoder}, fusion {s.fusion}"
        + ("" if s.vision_only else " (oracle: LiDAR-fitted upper bound, not vision-only)"),
        f"  settings              budget {_budget(c.get('budget'))}, codec {c.get('codec')} ({c.get('precision')}), "
        f"channel {c.get('channel')}, clock {c.get('clock')}"
        + (f" x{c.get('speed'):g}" if c.get("clock") != VIRTUAL else ""),
        "  mean per message          n/a (one CAV: no messages)" if alone else
        f"  mean per message       {s.mean_bytes_per_message / 1e6:8.4f} MB, {s.mean_gaussians_per_message:.0f} Gaussians",
        "                          IoU    mIoU",
        f"  single                {pct(s.iou_single)}  {pct(s.miou_single)}",
        "  collaborative           n/a    n/a  (one CAV: nobody to collaborate with)" if alone else
        f"  collaborative         {pct(s.iou)}  {pct(s.miou)}",
        "  packets               " + ", ".join(f"{k} {v}" for k, v in s.packets_by_status.items()),
        *_per_class_lines(s),
        f"  real-time factor      {s.realtime_factor}  ({s.frames_wall_s} s for the frames, {s.wall_s:.1f} s in all)",
    ]
    if s.cpu_ms_per_frame:
        total = sum(s.cpu_ms_per_frame.values())
        lines.append(f"  CPU per frame         {total:.0f} ms: " + ", ".join(
            f"{name} {ms:.0f}" for name, ms in sorted(s.cpu_ms_per_frame.items(), key=lambda kv: -kv[1]))
            + f" ({_cpu_budget(s.machine)})")
    if s.dropped_by_reason:
        lines.append("  messages dropped      " + ", ".join(f"{k} {v}" for k, v in s.dropped_by_reason.items())
                     + " (forged, replayed, malformed or too far ahead)")
    if not s.complete:
        lines.append(f"  INCOMPLETE            {s.reason}")
    if s.departed_agents:
        lines.append(f"  agents that left      {', '.join(s.departed_agents)}"
                     + ("; rejoined " + ", ".join(f"{r['agent']} at frame {r['frame']}" for r in s.rejoined_agents)
                        if s.rejoined_agents else ""))
    if s.skipped_inputs:
        lines.append(f"  unreadable inputs     {len(s.skipped_inputs)} file(s), first: {s.skipped_inputs[0]['file']}: "
                     f"{s.skipped_inputs[0]['reason']} (summary.json's skipped_inputs lists them)")
    if s.fallback_frames:
        lines.append("  fallback frames       " + ", ".join(f"{a} {n}" for a, n in s.fallback_frames.items())
                     + f" (encoded with {_fallback_name(s)} while the agent fell behind; --fallback none: never)")
    if s.skipped_frames:
        lines.append("  frames skipped        " + ", ".join(f"{a} {n}" for a, n in s.skipped_frames.items())
                     + " (behind the wall clock)")
        lines.append("                        " + _behind_hint(s))
    if len(s.egos) > 1:  # --ego all: each ego's own scores beside the pooled ones above
        lines.append("  per ego                single IoU / mIoU   collaborative IoU / mIoU")
        for ego, part in s.egos.items():
            lines.append(f"  {ego:<20} {pct(part.get('iou_single'))} / {pct(part.get('miou_single'))}      "
                         f"{pct(part.get('iou'))} / {pct(part.get('miou'))}")
    lines += [f"  warning               {w}" for w in s.warnings]
    return "\n".join(lines)


def _fallback_name(s: RunSummary) -> str:
    """The fallback checkpoint as --ckpt names it: 'fast' for the one shipped so, else its path."""
    path = Path(s.resolved.get("fallback") or "")
    shipped = path.parent.name == "weights" and path.stem.startswith("vogs_cp_")
    return path.stem.removeprefix("vogs_cp_") if shipped else str(path)


def _behind_hint(s: RunSummary) -> str:
    """What to try when agents fell behind the wall clock: a lighter model where the run had the learned
    encoder on another checkpoint than `fast`, a slower clock, more machines."""
    checkpoint = s.resolved.get("checkpoint")
    lighter = s.encoder == "learned" and (checkpoint is None or Path(checkpoint).name != "vogs_cp_fast.pt")
    return (("the cores did not keep up: try --ckpt fast (half the Gaussians, a quarter less CPU), "
             if lighter else "the cores did not keep up: try ") + "a lower --speed or more hosts (--host-prefix)")


def _budget(value) -> str:
    if value is None:
        return "none"
    return f"{value / 1000:g} kB per ego and frame" if value >= 1000 else f"{value} B per ego and frame"
