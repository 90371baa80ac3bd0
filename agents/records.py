"""The records a run writes, written and read only through this module.

- ``FrameRow``: one line of ``<out>/frames.jsonl`` per ego frame, with one ``RxEntry`` per sender;
- ``TxRecord``: one line of ``<out>/tx.jsonl`` per packet an agent sent;
- ``EgoPart``: ``<out>/egos/<ego>.json``, what one ego accumulated (its metric state included, so the
  launcher can merge the egos of a run exactly);
- ``RunSummary``: ``<out>/summary.json``.

``RxTotals.of_rows`` is the one aggregation of the packets of many rows (counts by status and reason,
the mean size of a message): the ego's part and the run's summary both take it, and the sweep's table
reads it back from the summaries. Every record round-trips through ``to_json`` / ``from_json``; fields
that hold a wall-clock time end in ``_wall_ms`` or ``_wall_s`` (docs/DESIGN.md, "Outputs").
"""

from __future__ import annotations

import contextlib
import json
import os
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, fields
from enum import StrEnum
from pathlib import Path
from typing import Any, ClassVar

from vogs_cp.errors import VogsCpError

FRAMES_FILE = "frames.jsonl"
TX_FILE = "tx.jsonl"
INPUTS_FILE = "skipped_inputs.jsonl"
SUMMARY_FILE = "summary.json"
EGOS_DIR = "egos"


class RecordError(VogsCpError):
    """A record file that cannot be read back: the message names the file and the field."""


class PacketStatus(StrEnum):
    """What became of one sender's packet at an ego in one frame."""

    FUSED = "fused"  # decoded, verified, in time: fused with the ego's own Gaussians
    LATE = "late"  # arrived after the fusion deadline
    LOST = "lost"  # the channel lost it (reason: loss, queue_age, range, ...) or it never arrived (missing)
    REJECTED = "rejected"  # it arrived but failed to decode or verify (reason: the ProtocolError's)
    OUT_OF_RANGE = "out_of_range"  # the sender was beyond the communication range: nothing was sent
    MISSING = "missing"  # an in-range peer sent nothing (reason: departed, skipped, no_beacon, no_packet)


class FrameStatus(StrEnum):
    """What an agent did with one of its frames."""

    SCORED = "scored"  # the ego closed it: fused, splatted, scored (a sender: sent)
    SKIPPED = "skipped"  # real-time clock: the agent was still busy with an earlier frame when it was captured


PACKET_STATUSES: tuple[str, ...] = tuple(s.value for s in PacketStatus)
FRAME_STATUSES: tuple[str, ...] = tuple(s.value for s in FrameStatus)
TX_STATUSES = ("sent", "skipped")


class _Record:
    """JSON round trip of a frozen dataclass: optional fields (``_OMIT_WHEN_NONE``) are left out when None."""

    _OMIT_WHEN_NONE: ClassVar[tuple[str, ...]] = ()

    def to_json(self) -> dict[str, Any]:
        out = {}
        for f in fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            if value is None and f.name in self._OMIT_WHEN_NONE:
                continue
            out[f.name] = _plain(value)
        return out

    @classmethod
    def from_json(cls, data: Mapping[str, Any], *, where: str = "record"):
        if not isinstance(data, Mapping):
            raise RecordError(f"{where}: expected a JSON object, got {type(data).__name__}")
        known = {f.name for f in fields(cls)}  # type: ignore[arg-type]
        unknown = sorted(set(data) - known)
        if unknown:
            raise RecordError(f"{where}: unknown field(s) {', '.join(unknown)} in a {cls.__name__}")
        missing = [f.name for f in fields(cls) if f.name not in data and f.name not in cls._OMIT_WHEN_NONE]  # type: ignore[arg-type]
        if missing:
            raise RecordError(f"{where}: a {cls.__name__} lacks the field(s) {', '.join(missing)}")
        return cls(**{k: cls._field_from_json(k, v) for k, v in data.items()})

    @classmethod
    def _field_from_json(cls, name: str, value: Any) -> Any:
        return value


def _plain(value: Any) -> Any:
    if isinstance(value, _Record):
        return value.to_json()
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, StrEnum):
        return value.value
    return value


@dataclass(frozen=True)
class RxEntry(_Record):
    """One sender's packet at an ego in one frame (a row's ``rx`` list)."""

    sender: str
    bytes: int  # the encoded packet on the wire, header and signature included (0: nothing sent)
    n_gaussians: int | None  # None until decoded (lost, rejected, not arrived)
    latency_ms: float | None  # the channel model's (virtual clock) or the wall clock's (real-time)
    status: str  # a PacketStatus
    reason: str | None = None  # why lost or rejected
    from_frame: int | None = None  # a late packet of that earlier frame, used in this one (compensation)
    distance_m: float | None = None  # out_of_range: the distance between the two CAVs

    _OMIT_WHEN_NONE: ClassVar[tuple[str, ...]] = ("reason", "from_frame", "distance_m")

    def __post_init__(self) -> None:
        if self.status not in PACKET_STATUSES:
            raise RecordError(f"rx entry of {self.sender}: status {self.status!r} is not one of {PACKET_STATUSES}")

    @property
    def is_message(self) -> bool:
        """A packet of this frame that was decoded (fused or late): what the per-message means count."""
        return self.n_gaussians is not None and self.status in (PacketStatus.FUSED, PacketStatus.LATE) \
            and self.from_frame is None


@dataclass(frozen=True)
class FrameRow(_Record):
    """One ego frame: what arrived, what was fused, the scores against the collaborative GT, timings."""

    frame: int
    t_capture_ns: int
    ego: str
    timestamp: str  # the dataset's timestamp of the frame
    status: str  # a FrameStatus
    encoder: str  # as the ego ran them: "oracle" or "learned"
    fusion: str  # "single", "zero-shot" or "learned"
    vision_only: bool  # the ego's Gaussians came from cameras alone (not the LiDAR oracle)
    rx: tuple[RxEntry, ...]
    rx_bytes: int  # bytes of the packets fused
    n_gaussians_ego: int
    n_gaussians_fused: int
    iou: float | None  # fused scene vs collaborative GT, percent
    miou: float | None
    iou_single: float | None  # the ego's own Gaussians vs collaborative GT
    miou_single: float | None
    iou_ego_gt: float | None  # fused scene vs the ego's own GT
    miou_ego_gt: float | None
    encode_wall_ms: float
    own_splat_wall_ms: float  # the ego's own splat, on the encoder thread
    decode_wall_ms: float
    fuse_wall_ms: float
    splat_wall_ms: float
    score_wall_ms: float
    start_lag_wall_ms: float  # wall time from the frame's capture to the ego starting it (real-time clock; else 0)
    reason: str | None = None  # why skipped
    fallback: bool | None = None  # True: the ego's own Gaussians and its fusion were the fallback checkpoint's

    _OMIT_WHEN_NONE: ClassVar[tuple[str, ...]] = ("reason", "fallback")

    def __post_init__(self) -> None:
        if self.status not in FRAME_STATUSES:
            raise RecordError(f"frame {self.frame} of {self.ego}: status {self.status!r} is not one of {FRAME_STATUSES}")

    @classmethod
    def skipped(cls, *, frame: int, t_capture_ns: int, ego: str, timestamp: str, reason: str, encoder: str,
                fusion: str, vision_only: bool, start_lag_wall_ms: float) -> FrameRow:
        """The row of a frame the ego did not work on: nothing fused, no scores."""
        return cls(frame=frame, t_capture_ns=t_capture_ns, ego=ego, timestamp=timestamp, status=FrameStatus.SKIPPED,
                   encoder=encoder, fusion=fusion, vision_only=vision_only, rx=(), rx_bytes=0, n_gaussians_ego=0,
                   n_gaussians_fused=0, iou=None, miou=None, iou_single=None, miou_single=None, iou_ego_gt=None,
                   miou_ego_gt=None, encode_wall_ms=0.0, own_splat_wall_ms=0.0, decode_wall_ms=0.0, fuse_wall_ms=0.0,
                   splat_wall_ms=0.0, score_wall_ms=0.0, start_lag_wall_ms=start_lag_wall_ms, reason=reason)

    @classmethod
    def _field_from_json(cls, name: str, value: Any) -> Any:
        if name == "rx":
            return tuple(RxEntry.from_json(e, where=f"rx entry {i}") for i, e in enumerate(value))
        return value

    def fused_entries(self) -> list[RxEntry]:
        """The packets of this frame that were fused (a held late packet of an earlier frame not included)."""
        return [e for e in self.rx if e.status == PacketStatus.FUSED and e.from_frame is None]


@dataclass(frozen=True)
class TxRecord(_Record):
    """One packet an agent sent, or one it skipped (a line of tx.jsonl)."""

    sender: str
    receiver: str
    frame: int
    seq: int | None  # None when skipped
    bytes: int  # on the wire
    n_gaussians: int  # in the packet
    n_gaussians_in_roi: int  # in the receiver's ROI before the budget's selection
    codec: str
    status: str = "sent"  # "sent" or "skipped" (real-time clock: busy with an earlier frame)
    start_lag_wall_ms: float = 0.0  # wall time from the frame's capture to the sender starting it (real-time clock)
    reason: str | None = None  # why skipped
    codec_options: dict | None = None  # compact's options, every one (its precision preset's bits included)
    fallback: bool | None = None  # True: its Gaussians came from the fallback checkpoint (--fallback)

    _OMIT_WHEN_NONE: ClassVar[tuple[str, ...]] = ("reason", "codec_options", "fallback")

    def __post_init__(self) -> None:
        if self.status not in TX_STATUSES:
            raise RecordError(f"tx of {self.sender}: status {self.status!r} is not one of {TX_STATUSES}")


INPUT_DROPS = ("frame", "gt")  # what an unreadable file cost: the CAV's part in a frame, or its points in a GT


@dataclass(frozen=True)
class SkippedInput(_Record):
    """A dataset file a vehicle could not read, and what it left out for it (a line of skipped_inputs.jsonl)."""

    cav: str  # the vehicle that found it
    frame: int
    timestamp: str
    file: str
    reason: str
    dropped: str  # "frame": that CAV took no part in the frame (the ego: the frame has no scores);
    # "gt": another CAV's points left out of this ego's collaborative ground truth

    def __post_init__(self) -> None:
        if self.dropped not in INPUT_DROPS:
            raise RecordError(f"skipped input {self.file}: dropped {self.dropped!r} is not one of {INPUT_DROPS}")


@dataclass(frozen=True)
class RxTotals(_Record):
    """Packets of many rows: counts by status and reason, and the mean message (bytes and Gaussians)."""

    packets_by_status: dict[str, int]
    rejected_by_reason: dict[str, int]
    lost_by_reason: dict[str, int]
    mean_bytes_per_message: float
    mean_gaussians_per_message: float

    @classmethod
    def of_rows(cls, rows: Iterable[FrameRow], *, malformed: Mapping[str, int] | None = None) -> RxTotals:
        """``malformed``: rx messages that failed before they could join a row, by reason (counted as rejected)."""
        entries = [e for row in rows for e in row.rx]
        status = Counter(e.status for e in entries)
        rejected = Counter(e.reason or "" for e in entries if e.status == PacketStatus.REJECTED)
        rejected.update(malformed or {})
        lost = Counter(e.reason or "loss" for e in entries if e.status == PacketStatus.LOST)
        messages = [e for e in entries if e.is_message]
        n = len(messages)
        return cls(
            packets_by_status={s: int(status.get(s, 0)) for s in PACKET_STATUSES},
            rejected_by_reason=dict(rejected),
            lost_by_reason=dict(lost),
            mean_bytes_per_message=sum(e.bytes for e in messages) / n if n else 0.0,
            mean_gaussians_per_message=sum(e.n_gaussians for e in messages) / n if n else 0.0,
        )


@dataclass(frozen=True)
class Scores(_Record):
    """Accumulated scores of one metric (``OccupancyMetric.compute``) as summaries carry them."""

    iou: float | None
    miou: float | None
    per_class: dict[str, float | None]  # class name -> IoU in label order (building .. bridge), None where absent
    bev: dict[str, float | None]
    absent_classes: list[str]  # names of the classes absent from both GT and prediction

    @classmethod
    def of(cls, computed: Mapping[str, Any]) -> Scores:
        from vogs_cp_core.gaussians import CLASS_NAMES  # torch: not for the readers of records (sweep --help)

        per_class = {CLASS_NAMES[int(k)]: v for k, v in sorted(computed["per_class"].items(), key=lambda kv: int(kv[0]))}
        return cls(computed["iou"], computed["miou"], per_class, dict(computed.get("bev") or {}),
                   [CLASS_NAMES[int(k)] for k in computed.get("absent") or []])


@dataclass(frozen=True)
class Accumulated(_Record):
    """Scores and packets accumulated over a run: what an ego's part and the run's summary both hold."""

    iou: float | None  # fused scene vs collaborative GT, percent
    miou: float | None
    iou_single: float | None  # the ego's own Gaussians vs collaborative GT
    miou_single: float | None
    per_class: dict[str, float | None]  # class name -> IoU of the fused scene in label order, None where absent
    per_class_single: dict[str, float | None]
    bev: dict[str, float | None]
    absent_classes: list[str]
    packets_by_status: dict[str, int]
    rejected_by_reason: dict[str, int]
    lost_by_reason: dict[str, int]
    mean_bytes_per_message: float
    mean_gaussians_per_message: float

    @staticmethod
    def fields_of(collab: Scores, single: Scores, totals: RxTotals) -> dict[str, Any]:
        """The accumulated fields from the two metrics' scores and the packet totals."""
        return dict(iou=collab.iou, miou=collab.miou, iou_single=single.iou, miou_single=single.miou,
                    per_class=collab.per_class, per_class_single=single.per_class, bev=collab.bev,
                    absent_classes=collab.absent_classes, **totals.to_json())


@dataclass(frozen=True)
class EgoPart(Accumulated):
    """What one ego accumulated over the run (``egos/<ego>.json``)."""

    ego: str
    iou_ego_gt: float | None  # fused scene vs the ego's own GT
    miou_ego_gt: float | None
    metric_state: dict[str, Any] = field(repr=False)  # {"collab": ..., "single": ...} OccupancyMetric states

    def public_json(self) -> dict[str, Any]:
        """As the run summary lists it (no metric state)."""
        out = self.to_json()
        del out["metric_state"]
        return out


@dataclass(frozen=True)
class RunSummary(Accumulated):
    """The whole run (``summary.json``): its configuration, versions, and scores accumulated over all egos."""

    _OMIT_WHEN_NONE: ClassVar[tuple[str, ...]] = ("cpu_ms_per_frame", "machine", "skipped_inputs",
                                                  "rejoined_agents", "fallback_frames")  # older
    # summaries lack them

    run_id: str
    config: dict[str, Any]  # the RunConfig as given (raw values such as "auto" or null)
    resolved: dict[str, Any]  # what the launcher resolved them to (scenario, CAVs, egos, encoder, fusion)
    versions: dict[str, str]
    seed: int
    encoder: str
    fusion: str
    vision_only: bool
    frames: int
    rows: int
    departed_agents: list[str]
    skipped_frames: dict[str, int]  # agent -> frames it skipped (real-time clock)
    device: str  # where the encoder and the fusion module ran: "cpu" or "cuda[:N]"
    warnings: list[str]  # what the run fell back on or could not honour (also printed on the terminal)
    egos: dict[str, dict[str, Any]]  # ego -> its EgoPart without the metric state
    wall_s: float
    frames_wall_s: float | None
    realtime_factor: float | None  # simulated seconds per wall second over the frames themselves
    complete: bool  # the run reached its last frame
    reason: str | None  # why it stopped early (None when complete)
    dropped_by_reason: dict[str, int]  # "<kind>/<reason>" -> messages refused (bad signature, wrong role, ...)
    dropped_by_process: dict[str, dict[str, int]]  # the same for each process that refused them
    # process (an agent's CAV id, "broker") -> its CPU milliseconds per frame over the frames (Linux; None
    # elsewhere or when the run stopped early): agents/launch/cputime.py
    cpu_ms_per_frame: dict[str, float] | None = None
    # the launcher's machine (cputime.machine: CPU model, vector extension, cores), what the timings ran on
    machine: dict[str, Any] | None = None
    # dataset files that could not be read, one entry per file and reason: {file, reason, dropped, frames, cavs}
    skipped_inputs: list[dict[str, Any]] | None = None
    # agents restarted mid-run (``vogs-cp agent --rejoin``), each with the frame it took the run up from: {agent, frame}
    rejoined_agents: list[dict[str, Any]] | None = None
    # real-time clock: agent -> frames it encoded with the fallback checkpoint (--fallback; None: no fallback)
    fallback_frames: dict[str, int] | None = None


# --------------------------------------------------------------------------------------------- files


class OutputError(RecordError):
    """A run's output file could not be written (a full disk, a lost mount): what was written before stays."""


def append_line(path: Path, record: _Record) -> None:
    """Append one JSON line with a single write, so lines of several processes never interleave. A write that
    fails (a full disk) leaves no half line: the file is cut back to where it was, and OutputError names it."""
    line = (json.dumps(record.to_json(), sort_keys=True) + "\n").encode()
    try:
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    except OSError as exc:
        raise OutputError(f"cannot write {path}: {exc.strerror or exc}") from None
    try:
        size = os.fstat(fd).st_size
        try:
            written = os.write(fd, line)
        except OSError as exc:
            written, failure = 0, exc
        else:
            failure = None if written == len(line) else OSError(f"only {written} of {len(line)} bytes written")
        if failure is not None:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, size)  # the rows so far stay whole
            raise OutputError(f"cannot write {path}: {getattr(failure, 'strerror', None) or failure} (its earlier "
                              "lines are intact)") from None
    finally:
        os.close(fd)


def _read_lines(path: Path, kind: type[_Record]) -> list:
    if not path.exists():
        return []
    records = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            data = json.loads(line)
        except ValueError as exc:
            raise RecordError(f"{path}:{number}: not a JSON line ({exc})") from None
        records.append(kind.from_json(data, where=f"{path}:{number}"))
    return records


def read_rows(out: Path) -> list[FrameRow]:
    return _read_lines(Path(out) / FRAMES_FILE, FrameRow)


def read_tx(out: Path) -> list[TxRecord]:
    return _read_lines(Path(out) / TX_FILE, TxRecord)


def read_skipped_inputs(out: Path) -> list[SkippedInput]:
    return _read_lines(Path(out) / INPUTS_FILE, SkippedInput)


def skipped_inputs_by_file(records: list[SkippedInput]) -> list[dict[str, Any]]:
    """One entry per file and reason, in the order first found: what summary.json's ``skipped_inputs`` holds."""
    grouped: dict[tuple[str, str, str], list[SkippedInput]] = {}
    for r in records:
        grouped.setdefault((r.file, r.reason, r.dropped), []).append(r)
    return [{"file": file, "reason": reason, "dropped": dropped, "frames": sorted({r.frame for r in rs}),
             "cavs": sorted({r.cav for r in rs}, key=int)} for (file, reason, dropped), rs in grouped.items()]


def write_json(path: Path, record: _Record) -> None:
    """Write atomically: a reader never sees half a file."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(json.dumps(record.to_json(), indent=2))  # in field order: per-class scores in label order
        tmp.replace(path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()  # no empty or half .tmp left beside the outputs
        raise OutputError(f"cannot write {path}: {exc.strerror or exc}") from None


def _read_json(path: Path, kind: type[_Record]):
    try:
        data = json.loads(Path(path).read_text())
    except OSError as exc:
        raise RecordError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except ValueError as exc:
        raise RecordError(f"{path}: not JSON ({exc})") from None
    return kind.from_json(data, where=str(path))


def write_ego_part(out: Path, part: EgoPart) -> Path:
    path = Path(out) / EGOS_DIR / f"{part.ego}.json"
    write_json(path, part)
    return path


def read_ego_parts(out: Path) -> list[EgoPart]:
    return [_read_json(p, EgoPart) for p in sorted((Path(out) / EGOS_DIR).glob("*.json"))]


def write_summary(out: Path, summary: RunSummary) -> Path:
    path = Path(out) / SUMMARY_FILE
    write_json(path, summary)
    return path


def read_summary(path: Path) -> RunSummary:
    """``path``: a summary.json or the run folder holding it."""
    path = Path(path)
    return _read_json(path / SUMMARY_FILE if path.is_dir() else path, RunSummary)
