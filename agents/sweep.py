"""Parameter sweeps: a grid of virtual-clock runs, each a `vogs-cp run` subprocess, and their table.

The grid is the product of the swept axes (`AXES`); each point is one `RunConfig` whose output folder
is `<sweep>/points/<slug>`. A point whose `summary.json` holds the same configuration is reused, so
an interrupted sweep resumes where it stopped. `sweep.jsonl` records what each invocation did to each
point (`start`, `ran`, `reused`, `failed`); `write_report` writes `sweep.csv`, `sweep.md` and the plots.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import logging
import math
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from vogs_cp.agents.config import ConfigError, RunConfig, config_to_argv, parse_bytes
from vogs_cp.errors import VogsCpError
from vogs_cp.protocol.codecs import CODECS

log = logging.getLogger(__name__)

POLL_S = 0.2
STOP_TIMEOUT_S = 30.0  # a stopped `vogs-cp run` first stops its own broker and agents
LOG_TAIL_LINES = 20
SWEEP_LOG = "sweep.jsonl"
_IGNORED_FIELDS = ("out", "rerun")  # where a point writes does not change what it measures


class SweepError(VogsCpError):
    """A bad sweep flag or value; the message names the flag."""


# --- axes -------------------------------------------------------------------------------------------------


def _number(text: str, flag: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise SweepError(f"{flag}: {text!r} is not a number") from None
    if not math.isfinite(value):
        raise SweepError(f"{flag}: {text!r} is not a finite number")
    return value


def _compact_number(value: float) -> str:
    """50.0 -> '50', 0.25 -> '0.25'; exact (repr), so distinct values keep distinct names."""
    return str(int(value)) if float(value).is_integer() else repr(float(value))


def _parse_budget(text: str, flag: str) -> int | None:
    if text.lower() in ("none", "unlimited", "inf"):
        return None
    try:
        return parse_bytes(text, name=flag)
    except ConfigError as exc:
        raise SweepError(str(exc)) from None


def _format_bytes(value: int | None) -> str:
    if value is None:
        return "none"
    for unit, size in (("MB", 1000**2), ("KB", 1000), ("MiB", 1024**2), ("KiB", 1024)):
        if value >= size and value % size == 0:
            return f"{value // size}{unit}"
    return f"{value}B"


def _parse_codec(text: str, flag: str) -> str:
    if text not in CODECS:
        raise SweepError(f"{flag}: {text!r} is not one of {', '.join(CODECS)}")
    return text


def _parse_count(text: str, flag: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise SweepError(f"{flag}: {text!r} is not a whole number") from None
    if value < 1:
        raise SweepError(f"{flag}: {value} must be at least 1")
    return value


_RATE = re.compile(r"^(\d+(?:\.\d+)?(?:[eE]\d+)?)\s*([kKmMgG]?)(?:bps|bit/s)?$")
_RATE_UNITS = {"": 1.0, "k": 1e3, "m": 1e6, "g": 1e9}


def _parse_rate(text: str, flag: str) -> float:
    match = _RATE.match(text)
    if match is None:
        raise SweepError(f"{flag}: {text!r} is not a rate; use bit/s such as 6000000, 6e6, 6M or 27Mbps")
    value = float(match.group(1)) * _RATE_UNITS[match.group(2).lower()]
    if value <= 0:
        raise SweepError(f"{flag}: {text!r} must be a positive rate")
    return value


def _format_rate(value: float) -> str:
    for unit, size in (("Gbps", 1e9), ("Mbps", 1e6), ("kbps", 1e3)):
        if value >= size and (value / size).is_integer():
            return f"{int(value / size)}{unit}"
    return f"{_compact_number(value)}bps"


def _parse_latency(text: str, flag: str) -> float:
    value = _number(text, flag)
    if value < 0:
        raise SweepError(f"{flag}: {text!r} must not be negative (ms)")
    return value


def _parse_pose_noise(text: str, flag: str) -> tuple[float, float]:
    parts = text.split(":")
    if len(parts) > 2:
        raise SweepError(f"{flag}: {text!r} is not 'M' or 'M:DEG' (e.g. 0.2 or 0.2:0.5)")
    values = [_number(p, flag) for p in parts]
    if min(values) < 0:
        raise SweepError(f"{flag}: {text!r} must not be negative")
    return (values[0], values[-1])


def _format_pose_noise(value: tuple[float, float]) -> str:
    metres, degrees = value
    if metres == degrees:
        return _compact_number(metres)
    return f"{_compact_number(metres)}m{_compact_number(degrees)}deg"


@dataclass(frozen=True)
class Axis:
    """One sweepable setting: its flag, the `RunConfig` field it sets, and how its values read and print."""

    name: str  # key of the axis in sweep specs
    flag: str
    field: str  # RunConfig field
    parse: Callable[[str, str], Any]  # (text, flag) -> value
    slug: Callable[[Any], str]  # value -> part of a folder name
    columns: Callable[[Any], dict[str, Any]]  # value -> CSV cells
    label: str  # column / axis title in the markdown table and plots
    help: str


AXES: tuple[Axis, ...] = (
    Axis("budgets", "--budgets", "budget", _parse_budget, _format_bytes,
         lambda v: {"budget_bytes": "" if v is None else v}, "budget",
         "per-frame byte budgets of the ego, e.g. 20KB,300KB,none"),
    Axis("codecs", "--codecs", "codec", _parse_codec, str, lambda v: {"codec": v}, "codec",
         f"wire codecs, from {', '.join(CODECS)}"),
    Axis("gaussians", "--gaussians", "max_gaussians", _parse_count, str, lambda v: {"max_gaussians": v},
         "Gaussians", "Gaussians per agent and frame, e.g. 6400,25600"),
    Axis("rates", "--rates", "rate_bps", _parse_rate, _format_rate, lambda v: {"rate_bps": v}, "rate",
         "link rates in bit/s, e.g. 6M,27M"),
    Axis("latencies", "--latencies", "latency_ms", _parse_latency, lambda v: f"{_compact_number(v)}ms",
         lambda v: {"latency_ms": v}, "latency (ms)", "base link latencies in ms, e.g. 0,50,100"),
    Axis("pose_noise", "--pose-noise", "pose_noise", _parse_pose_noise, _format_pose_noise,
         lambda v: {"pose_noise_m": v[0], "pose_noise_deg": v[1]}, "pose noise",
         "pose-noise sigmas, 'M' (m and degrees alike) or 'M:DEG', e.g. 0,0.2,0.5"),
    Axis("agents", "--agents", "cavs", _parse_count, str, lambda v: {"agents": v}, "agents",
         "numbers of CAVs taking part, e.g. 2,3"),
)
AXES_BY_NAME: dict[str, Axis] = {axis.name: axis for axis in AXES}
_SLUG_NAMES = {"budgets": "budget", "codecs": "codec", "gaussians": "gaussians", "rates": "rate",
               "latencies": "latency", "pose_noise": "pose", "agents": "agents"}


def parse_axis(name: str, text: str) -> tuple[Any, ...]:
    """'20KB,300KB,none' -> (20000, 300000, None) for the axis ``name``; rejects empty items and repeats."""
    axis = AXES_BY_NAME[name]
    items = [item.strip() for item in str(text).split(",")]
    if not items or any(not item for item in items):
        raise SweepError(f"{axis.flag}: {text!r} has an empty item; give a comma list of values")
    values = tuple(axis.parse(item, axis.flag) for item in items)
    seen: dict[Any, str] = {}
    for item, value in zip(items, values, strict=True):
        if value in seen:
            raise SweepError(f"{axis.flag}: {item!r} repeats {seen[value]!r}")
        seen[value] = item
    return values


# --- grid -------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SweepPoint:
    """One run of the grid."""

    values: tuple[tuple[str, Any], ...]  # (axis name, value) in AXES order, swept axes only
    slug: str  # folder name under <sweep>/points
    config: RunConfig  # out = <sweep>/points/<slug>, rerun = "none"

    def value(self, axis: str) -> Any:
        return dict(self.values)[axis]


def point_slug(values: Sequence[tuple[str, Any]]) -> str:
    """(('codecs', 'f16'), ('gaussians', 6400)) -> 'codec-f16_gaussians-6400'; 'base' when nothing is swept."""
    parts = [f"{_SLUG_NAMES[name]}-{AXES_BY_NAME[name].slug(value)}" for name, value in values]
    return "_".join(parts) or "base"


def expand_grid(base: RunConfig, axes: Mapping[str, Sequence[Any]], *, out: str | Path) -> list[SweepPoint]:
    """The product of ``axes`` (axis name -> values), in AXES order with the last axis varying fastest."""
    unknown = sorted(set(axes) - set(AXES_BY_NAME))
    if unknown:
        raise SweepError(f"unknown sweep axes {', '.join(unknown)} (known: {', '.join(AXES_BY_NAME)})")
    names = [axis.name for axis in AXES if axis.name in axes]
    for name in names:
        if not axes[name]:
            raise SweepError(f"{AXES_BY_NAME[name].flag}: no values")
    points = []
    for combo in itertools.product(*(axes[name] for name in names)):
        values = tuple(zip(names, combo, strict=True))
        slug = point_slug(values)
        settings = {AXES_BY_NAME[name].field: value for name, value in values}
        config = replace(base, **settings, out=str(Path(out) / "points" / slug), rerun="none")
        points.append(SweepPoint(values, slug, config))
    return points


# --- running ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PointOutcome:
    point: SweepPoint
    status: str  # "ran", "reused" or "failed"
    summary: dict | None  # the point's summary.json (None when it failed)
    log_path: Path
    returncode: int | None = None
    wall_s: float | None = None
    log_tail: str = ""


def _comparable(config: Mapping[str, Any]) -> dict[str, Any]:
    plain = json.loads(json.dumps(dict(config)))
    return {k: v for k, v in plain.items() if k not in _IGNORED_FIELDS}


def finished_summary(point: SweepPoint) -> dict | None:
    """The point's summary.json if a finished run with the same configuration left it, else None."""
    path = Path(point.config.out) / "summary.json"
    try:
        summary = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(summary, dict) or not isinstance(summary.get("config"), dict):
        return None
    return summary if _comparable(summary["config"]) == _comparable(point.config.to_json()) else None


def point_argv(point: SweepPoint) -> list[str]:
    """The `python -m vogs_cp run ...` command of one point."""
    return [sys.executable, "-m", "vogs_cp", "run", *config_to_argv(point.config), "--quiet",
            "--log-level", "WARNING"]


def _tail(path: Path, lines: int = LOG_TAIL_LINES) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return "(no log)"


@dataclass
class _Running:
    point: SweepPoint
    proc: subprocess.Popen
    log_path: Path
    started: float


def _start(point: SweepPoint, *, log_dir: Path, env: Mapping[str, str]) -> _Running:
    log_path = log_dir / f"{point.slug}.log"
    with open(log_path, "wb") as handle:
        # Its own session: a terminal's Ctrl-C reaches only the sweep, which stops each run in turn.
        proc = subprocess.Popen(point_argv(point), stdout=handle, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, env=dict(env), start_new_session=True)
    return _Running(point, proc, log_path, time.monotonic())


def _kill_run_tree(out: Path) -> None:
    """Kill the broker and agents of a run whose launcher had to be killed (their PIDs are in run.json)."""
    try:
        run = json.loads((out / "run.json").read_text())
        pids = [int(p) for p in run.get("agents", {}).values()] + [int(run["broker_pid"])]
    except (OSError, ValueError, KeyError, TypeError):
        return
    for pid in pids:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(pid, signal.SIGKILL)


def _stop(running: Sequence[_Running]) -> None:
    for job in running:
        if job.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                job.proc.send_signal(signal.SIGINT)  # the launcher stops its broker and agents on SIGINT
    deadline = time.monotonic() + STOP_TIMEOUT_S
    for job in running:
        try:
            job.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.warning("point %s did not stop on SIGINT; killing it", job.point.slug)
            job.proc.kill()
            job.proc.wait()
            _kill_run_tree(Path(job.point.config.out))


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    def on_term(signum, frame):
        raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGTERM, on_term)
    except ValueError:  # not the main thread: leave signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def child_env(base: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment of a point's run: one math thread per process unless the caller set one."""
    env = dict(os.environ if base is None else base)
    env.setdefault("OMP_NUM_THREADS", "1")
    env["PYTHONUNBUFFERED"] = "1"
    return env


def default_jobs() -> int:
    """Half the usable cores: each run is itself a broker plus one process per CAV."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:
        cores = os.cpu_count() or 1
    return max(1, cores // 2)


def _record(out: Path, event: dict) -> None:
    with open(out / SWEEP_LOG, "a") as handle:
        handle.write(json.dumps(event, sort_keys=True) + "\n")


def run_sweep(points: Sequence[SweepPoint], *, out: str | Path, jobs: int | None = None, progress: bool = True,
              env: Mapping[str, str] | None = None) -> list[PointOutcome]:
    """Run every point not already finished, ``jobs`` at a time; -> one outcome per point, in grid order.

    A failed point is logged with its log tail and the others go on. Ctrl-C or SIGTERM stops the
    running points (each stops its own processes) and raises KeyboardInterrupt; finished points
    stay finished, so the next invocation resumes.
    """
    from tqdm import tqdm

    out = Path(out)
    jobs = default_jobs() if jobs is None else jobs
    if jobs < 1:
        raise SweepError(f"--jobs must be at least 1, got {jobs}")
    slugs = [p.slug for p in points]
    if len(set(slugs)) != len(slugs):
        raise SweepError("two sweep points share one folder name; the axis values repeat")
    log_dir = out / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    env = child_env(env)
    invocation = f"{time.strftime('%Y-%m-%dT%H:%M:%S')}-{os.getpid()}"
    outcomes: dict[str, PointOutcome] = {}
    pending: list[SweepPoint] = []
    for point in points:
        summary = finished_summary(point)
        if summary is None:
            pending.append(point)
            continue
        outcomes[point.slug] = PointOutcome(point, "reused", summary, log_dir / f"{point.slug}.log")
        _record(out, {"event": "reused", "slug": point.slug, "invocation": invocation})
    bar = tqdm(total=len(points), initial=len(outcomes), desc="sweep", unit="point", disable=not progress,
               file=sys.stderr)
    running: list[_Running] = []
    failed = 0
    try:
        with _sigterm_as_interrupt():
            while pending or running:
                while pending and len(running) < jobs:
                    point = pending.pop(0)
                    Path(point.config.out).mkdir(parents=True, exist_ok=True)
                    job = _start(point, log_dir=log_dir, env=env)
                    running.append(job)
                    _record(out, {"event": "start", "slug": point.slug, "invocation": invocation,
                                  "pid": job.proc.pid})
                time.sleep(POLL_S)
                for job in [j for j in running if j.proc.poll() is not None]:
                    running.remove(job)
                    outcome = _finish(job)
                    outcomes[job.point.slug] = outcome
                    failed += outcome.status == "failed"
                    _record(out, {"event": outcome.status, "slug": job.point.slug, "invocation": invocation,
                                  "returncode": outcome.returncode, "wall_s": outcome.wall_s})
                    if failed:
                        bar.set_postfix(failed=failed)
                    bar.update(1)
    except KeyboardInterrupt:
        _stop(running)
        raise
    finally:
        bar.close()
    return [outcomes[p.slug] for p in points]


def _finish(job: _Running) -> PointOutcome:
    wall_s = round(time.monotonic() - job.started, 3)
    code = job.proc.returncode
    summary = finished_summary(job.point) if code == 0 else None
    if summary is not None:
        return PointOutcome(job.point, "ran", summary, job.log_path, code, wall_s)
    tail = _tail(job.log_path)
    why = f"exit code {code}" if code != 0 else "no summary.json with its configuration"
    log.warning("sweep point %s failed (%s); the last lines of %s:\n%s", job.point.slug, why, job.log_path, tail)
    return PointOutcome(job.point, "failed", None, job.log_path, code, wall_s, tail)


# --- report -----------------------------------------------------------------------------------------------

METRIC_COLUMNS = ("iou", "miou", "iou_single", "miou_single", "mb_per_message", "gaussians_per_message",
                  "packets_fused", "packets_late", "packets_lost", "packets_rejected", "packets_out_of_range",
                  "realtime_factor")
PACKET_STATUSES = ("fused", "late", "lost", "rejected", "out_of_range")
PLOT_FILES = {"mb": "miou_vs_mb.png", "latency": "miou_vs_latency.png", "pose_noise": "miou_vs_pose_noise.png"}


def point_row(outcome: PointOutcome) -> dict[str, Any]:
    """One CSV row: the point's swept values, its status and its whole-run scores (empty when it failed)."""
    row: dict[str, Any] = {"point": outcome.point.slug}
    for name, value in outcome.point.values:
        row.update(AXES_BY_NAME[name].columns(value))
    row["status"] = "failed" if outcome.summary is None else "ok"
    summary = outcome.summary or {}
    packets = summary.get("packets_by_status", {})
    metrics = {
        "iou": summary.get("iou"),
        "miou": summary.get("miou"),
        "iou_single": summary.get("iou_single"),
        "miou_single": summary.get("miou_single"),
        "mb_per_message": None if outcome.summary is None else summary.get("mean_bytes_per_message", 0.0) / 1e6,
        "gaussians_per_message": summary.get("mean_gaussians_per_message"),
        **{f"packets_{s}": packets.get(s) for s in PACKET_STATUSES},
        "realtime_factor": summary.get("realtime_factor"),
    }
    row.update({k: "" if v is None else v for k, v in metrics.items()})
    return row


def write_csv(outcomes: Sequence[PointOutcome], path: str | Path) -> Path:
    import csv

    rows = [point_row(o) for o in outcomes]
    columns = list(rows[0]) if rows else ["point", "status", *METRIC_COLUMNS]
    path = Path(path)
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns, lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
    return path


def _cell(value: Any, digits: int) -> str:
    return "n/a" if value is None or value == "" else f"{value:.{digits}f}"


def markdown_table(outcomes: Sequence[PointOutcome]) -> str:
    """A markdown table of the points: swept values, MB and Gaussians per message, IoU and mIoU (percent)."""
    names = [name for name, _ in outcomes[0].point.values] if outcomes else []
    head = [AXES_BY_NAME[n].label for n in names] + ["MB / message", "Gaussians / message", "IoU", "mIoU",
                                                      "IoU single", "mIoU single", "fused", "late", "lost",
                                                      "real-time factor"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * len(names) + ["---:"] * (len(head) - len(names))) + "|"]
    for outcome in outcomes:
        cells = [_display(n, v) for n, v in outcome.point.values]
        s = outcome.summary
        if s is None:
            cells += ["failed"] + [""] * (len(head) - len(names) - 1)
        else:
            packets = s.get("packets_by_status", {})
            cells += [f"{s['mean_bytes_per_message'] / 1e6:.4f}", f"{s['mean_gaussians_per_message']:.0f}",
                      _cell(s.get("iou"), 2), _cell(s.get("miou"), 2), _cell(s.get("iou_single"), 2),
                      _cell(s.get("miou_single"), 2), *(str(packets.get(k, 0)) for k in ("fused", "late", "lost")),
                      _cell(s.get("realtime_factor"), 3)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _display(name: str, value: Any) -> str:
    if name == "budgets":
        return "none" if value is None else f"{value / 1000:g} kB"
    if name == "rates":
        return f"{value / 1e6:g} Mbit/s"
    if name == "pose_noise":
        return f"{value[0]:g} m, {value[1]:g} deg"
    if name == "latencies":
        return f"{value:g}"
    return str(value)


def _preamble(outcomes: Sequence[PointOutcome]) -> str:
    done = [o.summary for o in outcomes if o.summary is not None]
    failed = sum(o.summary is None for o in outcomes)
    if not done:
        return f"All {len(outcomes)} points failed."
    first = done[0]
    config, resolved = first.get("config", {}), first.get("resolved", {})
    where = "the embedded default scenario" if resolved.get("default_data") else f"`{resolved.get('data')}`"
    text = (f"{len(outcomes)} virtual-clock runs of {where} (scenario `{resolved.get('scenario')}`, "
            f"{first.get('frames')} frames, encoder `{first.get('encoder', config.get('encoder'))}`, "
            f"fusion `{first.get('fusion', config.get('fusion'))}`, "
            f"channel `{config.get('channel')}`). IoU and mIoU in percent, accumulated over the run against the "
            "collaborative ground truth; *single* is the ego's own Gaussians alone. MB / message: mean encoded "
            "packet size on the wire (header and signature included).")
    if first.get("encoder", config.get("encoder")) == "oracle":
        text += " The oracle encoder fits Gaussians to LiDAR: an upper bound, not vision-only."
    if failed:
        text += f" {failed} point(s) failed."
    return text


def write_markdown(outcomes: Sequence[PointOutcome], path: str | Path, *, command: str | None = None) -> Path:
    path = Path(path)
    made_by = f"Made by `{command}`.\n\n" if command else ""
    path.write_text(f"{made_by}{_preamble(outcomes)}\n\n{markdown_table(outcomes)}\n")
    return path


def _short(name: str, value: Any) -> str:
    """A swept value as a legend reads it: 'f16', '6400 Gaussians', '50 ms', '2 agents'."""
    if name == "budgets":
        return "no budget" if value is None else f"budget {value / 1000:g} kB"
    if name == "gaussians":
        return f"{value} Gaussians"
    if name == "latencies":
        return f"{value:g} ms"
    if name == "pose_noise":
        return f"pose noise {value[0]:g} m, {value[1]:g} deg"
    if name == "agents":
        return f"{value} agents"
    return _display(name, value)


def _series_label(values: Sequence[tuple[str, Any]]) -> str:
    return ", ".join(_short(n, v) for n, v in values) or "collaborative"


def _plot(outcomes: Sequence[PointOutcome], *, path: Path, x_of: Callable[[PointOutcome], float],
          grouped_by: Callable[[PointOutcome], tuple[tuple[str, Any], ...]], xlabel: str, title: str,
          note_of: Callable[[PointOutcome], str] = lambda o: "") -> Path:
    """mIoU of each series against x (solid), and the ego alone (dashed: one grey line when it is the same for all).

    ``note_of`` labels each point (the swept values that move it along x but do not name its series).
    """
    from matplotlib.figure import Figure

    groups: dict[tuple, list[PointOutcome]] = {}
    for outcome in outcomes:
        if outcome.summary is not None and outcome.summary.get("miou") is not None:
            groups.setdefault(grouped_by(outcome), []).append(outcome)
    singles = [o.summary.get("miou_single") for members in groups.values() for o in members]
    known = [v for v in singles if v is not None]
    one_single = bool(known) and max(known) - min(known) < 0.05
    fig = Figure(figsize=(6.4, 4.2), dpi=100)
    ax = fig.add_subplot()
    for index, (key, members) in enumerate(groups.items()):
        colour = f"C{index % 10}"
        members = sorted(members, key=x_of)
        xs = [x_of(o) for o in members]
        ys = [o.summary["miou"] for o in members]
        ax.plot(xs, ys, "o-", color=colour, label=_series_label(key))
        for x, y, outcome in zip(xs, ys, members, strict=True):
            if note := note_of(outcome):
                ax.annotate(note, (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7, color=colour)
        own = [o.summary.get("miou_single") for o in members]
        if not one_single and all(v is not None for v in own):
            ax.plot(xs, own, "x--", color=colour, alpha=0.6, label=f"{_series_label(key)}: ego alone")
    if one_single:
        ax.axhline(sum(known) / len(known), color="0.4", linestyle="--", label="ego alone")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("mIoU (%)")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    if groups:
        ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, format="png")
    return path


def write_plots(outcomes: Sequence[PointOutcome], *, out: str | Path, axes: Mapping[str, Sequence[Any]]) -> list[Path]:
    """The plots whose parameter was swept with more than one value (the files of PLOT_FILES)."""
    out = Path(out)
    many = {name for name, values in axes.items() if len(values) > 1}

    def others(excluded: set[str], *, lead: Callable[[PointOutcome], tuple] = lambda o: ()):
        # one series per combination of the other axes that take more than one value
        return lambda o: lead(o) + tuple((n, v) for n, v in o.point.values if n in many and n not in excluded)

    written = []
    if many & {"budgets", "codecs", "gaussians"}:
        written.append(_plot(
            outcomes, path=out / PLOT_FILES["mb"], x_of=lambda o: o.summary["mean_bytes_per_message"] / 1e6,
            grouped_by=others({"budgets", "gaussians", "codecs"}, lead=lambda o: (("codecs", o.point.config.codec),)),
            xlabel="MB per message",
            title="mIoU against communication volume" + (" (labels: Gaussians per agent)" if "gaussians" in many else ""),
            note_of=lambda o: ", ".join(str(v) if n == "gaussians" else _short(n, v) for n, v in o.point.values
                                        if n in many and n in ("budgets", "gaussians"))))
    if "latencies" in many:
        written.append(_plot(
            outcomes, path=out / PLOT_FILES["latency"], x_of=lambda o: o.point.value("latencies"),
            grouped_by=others({"latencies"}), xlabel="link latency (ms)", title="mIoU against latency"))
    if "pose_noise" in many:
        written.append(_plot(
            outcomes, path=out / PLOT_FILES["pose_noise"], x_of=lambda o: o.point.value("pose_noise")[0],
            grouped_by=others({"pose_noise"}), xlabel="pose-noise sigma (m; yaw in deg)",
            title="mIoU against pose noise"))
    return written


def write_report(outcomes: Sequence[PointOutcome], *, out: str | Path, axes: Mapping[str, Sequence[Any]],
                 command: str | None = None) -> list[Path]:
    """sweep.csv, sweep.md (headed by ``command`` when given) and the plots; -> the files written."""
    out = Path(out)
    return [write_csv(outcomes, out / "sweep.csv"), write_markdown(outcomes, out / "sweep.md", command=command),
            *write_plots(outcomes, out=out, axes=axes)]


__all__ = [
    "AXES",
    "AXES_BY_NAME",
    "Axis",
    "PointOutcome",
    "SweepError",
    "SweepPoint",
    "child_env",
    "default_jobs",
    "expand_grid",
    "finished_summary",
    "markdown_table",
    "parse_axis",
    "point_argv",
    "point_row",
    "point_slug",
    "run_sweep",
    "write_csv",
    "write_markdown",
    "write_plots",
    "write_report",
]
