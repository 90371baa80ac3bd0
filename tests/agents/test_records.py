"""The run's records: every field written and read back, the one aggregation of rows, the schema in docs/DESIGN.md."""

from __future__ import annotations

import json
import re
from dataclasses import fields
from pathlib import Path

import pytest

from vogs_cp.agents import records
from vogs_cp.agents.records import (
    Accumulated,
    EgoPart,
    FrameRow,
    PacketStatus,
    RecordError,
    RunSummary,
    RxEntry,
    RxTotals,
    Scores,
    SkippedInput,
    TxRecord,
    append_line,
    read_ego_parts,
    read_rows,
    read_summary,
    read_tx,
    write_ego_part,
    write_summary,
)

DESIGN = Path(__file__).resolve().parents[2] / "docs" / "DESIGN.md"


def entry(sender="1", status=PacketStatus.FUSED, **kw) -> RxEntry:
    values = dict(bytes=1000, n_gaussians=10, latency_ms=1.5)
    values.update(kw)
    return RxEntry(sender, status=status, **values)


def row(frame=0, rx=(), **kw) -> FrameRow:
    values = dict(t_capture_ns=frame * 100_000_000, ego="641", timestamp=f"{frame:06d}", status="scored",
                  encoder="learned", fusion="learned", vision_only=True, rx=tuple(rx), rx_bytes=0,
                  n_gaussians_ego=6400, n_gaussians_fused=6410, iou=50.5, miou=None, iou_single=40.0,
                  miou_single=20.25, iou_ego_gt=60.0, miou_ego_gt=30.0, encode_wall_ms=1.0, own_splat_wall_ms=2.0,
                  decode_wall_ms=3.0, fuse_wall_ms=4.0, splat_wall_ms=5.0, score_wall_ms=6.0, start_lag_wall_ms=7.0)
    values.update(kw)
    return FrameRow(frame=frame, **values)


def every_entry_kind() -> list[RxEntry]:
    return [entry("1"), entry("2", PacketStatus.LATE, latency_ms=140.0),
            entry("3", PacketStatus.REJECTED, n_gaussians=None, reason="signature"),
            entry("4", PacketStatus.LOST, n_gaussians=None, latency_ms=None, reason="queue_age"),
            entry("5", PacketStatus.OUT_OF_RANGE, bytes=0, n_gaussians=0, latency_ms=None, distance_m=81.25),
            entry("6", bytes=500, n_gaussians=4, latency_ms=None, from_frame=2),
            entry("7", PacketStatus.MISSING, bytes=0, n_gaussians=None, latency_ms=None, reason="departed")]


def test_a_row_with_every_field_and_entry_kind_round_trips_through_frames_jsonl(tmp_path):
    skipped = FrameRow.skipped(frame=2, t_capture_ns=2, ego="641", timestamp="000002", reason="behind",
                               encoder="learned", fusion="learned", vision_only=True, start_lag_wall_ms=12.5)
    rows = [row(0, every_entry_kind(), rx_bytes=1500), row(1, [entry("1", PacketStatus.LOST, reason=None)]), skipped,
            row(3, fallback=True)]
    for r in rows:
        append_line(tmp_path / records.FRAMES_FILE, r)
    assert read_rows(tmp_path) == rows
    line = json.loads((tmp_path / records.FRAMES_FILE).read_text().splitlines()[0])
    assert set(line) == {f.name for f in fields(FrameRow)} - {"reason", "fallback"}  # reason only where skipped,
    # fallback only where the fallback checkpoint made the frame
    # optional entry fields appear only where they apply
    assert [sorted(e) for e in line["rx"]][0] == ["bytes", "latency_ms", "n_gaussians", "sender", "status"]
    assert line["rx"][2]["reason"] == "signature" and line["rx"][4]["distance_m"] == 81.25
    assert line["rx"][5]["from_frame"] == 2 and "reason" not in line["rx"][5]


def test_tx_part_and_summary_round_trip(tmp_path):
    tx = [TxRecord("941", "493", 3, 7, 155_944, 1620, 4000, "f32", start_lag_wall_ms=3.5),
          TxRecord("941", "493", 4, None, 0, 0, 0, "f32", status="skipped", reason="behind"),
          TxRecord("941", "493", 5, 5, 80_000, 800, 2000, "f32", fallback=True)]
    for t in tx:
        append_line(tmp_path / records.TX_FILE, t)
    assert read_tx(tmp_path) == tx
    part = EgoPart(ego="493", iou=1.0, miou=2.0, iou_single=3.0, miou_single=4.0, iou_ego_gt=5.0, miou_ego_gt=6.0,
                   per_class={"building": 7.0, "fence": None}, per_class_single={"building": 8.0},
                   bev={"road": 9.0}, absent_classes=["fence"], packets_by_status={"fused": 1}, rejected_by_reason={"signature": 2},
                   lost_by_reason={"loss": 3}, mean_bytes_per_message=10.0, mean_gaussians_per_message=11.0,
                   metric_state={"collab": {"confusion": [[1, 2]]}, "single": {}})
    write_ego_part(tmp_path, part)
    assert read_ego_parts(tmp_path) == [part]
    assert "metric_state" not in part.public_json() and part.public_json()["ego"] == "493"
    values = {f.name: f"v-{f.name}" for f in fields(RunSummary)}
    summary = RunSummary(**values)
    write_summary(tmp_path, summary)
    assert read_summary(tmp_path) == summary == read_summary(tmp_path / records.SUMMARY_FILE)


def test_bad_records_name_the_file_line_and_field(tmp_path):
    path = tmp_path / records.FRAMES_FILE
    append_line(path, row(0))
    with open(path, "a") as handle:
        handle.write('{"frame": 1}\n')
    with pytest.raises(RecordError, match=r"frames.jsonl:2: a FrameRow lacks the field\(s\) t_capture_ns"):
        read_rows(tmp_path)
    path.write_text(json.dumps({**row(0).to_json(), "colour": "blue"}) + "\n")
    with pytest.raises(RecordError, match="frames.jsonl:1: unknown field"):
        read_rows(tmp_path)
    path.write_text("{not json\n")
    with pytest.raises(RecordError, match="frames.jsonl:1: not a JSON line"):
        read_rows(tmp_path)
    with pytest.raises(RecordError, match="status 'arrived' is not one of"):
        entry("1", "arrived")
    with pytest.raises(RecordError, match="summary.json: cannot read"):
        read_summary(tmp_path)


def test_rx_totals_count_every_entry_and_average_only_this_frames_messages():
    rows = [row(0, every_entry_kind()), row(1, [entry("1", bytes=3000, n_gaussians=30)])]
    totals = RxTotals.of_rows(rows, malformed={"bad_magic": 2, "signature": 1})
    assert totals.packets_by_status == {"fused": 3, "late": 1, "lost": 1, "rejected": 1, "out_of_range": 1,
                                        "missing": 1}
    assert totals.rejected_by_reason == {"signature": 2, "bad_magic": 2}
    assert totals.lost_by_reason == {"queue_age": 1}
    # messages: the fused and late packets of their own frame (1000, 1000, 3000 bytes; 10, 10, 30 Gaussians)
    assert totals.mean_bytes_per_message == pytest.approx(5000 / 3)
    assert totals.mean_gaussians_per_message == pytest.approx(50 / 3)
    empty = RxTotals.of_rows([])
    assert empty.mean_bytes_per_message == 0.0 and set(empty.packets_by_status) == set(records.PACKET_STATUSES)


def test_scores_name_the_classes_in_label_order_and_summaries_keep_that_order(tmp_path):
    computed = {"iou": 1.0, "miou": 2.0, "per_class": {12: 5.0, 2: None, 10: 3.0, 1: 4.0}, "bev": {"road": 1.0},
                "absent": [2]}
    scores = Scores.of(computed)
    assert list(scores.per_class) == ["building", "fence", "guard rail", "bridge"]
    assert scores.per_class["guard rail"] == 3.0 and scores.absent_classes == ["fence"]
    values = {f.name: f"v-{f.name}" for f in fields(RunSummary)}
    write_summary(tmp_path, RunSummary(**{**values, "per_class": scores.per_class}))
    assert list(json.loads((tmp_path / records.SUMMARY_FILE).read_text())["per_class"]) == list(scores.per_class)


def test_a_lost_packet_without_a_reason_counts_as_loss():
    assert RxTotals.of_rows([row(0, [entry("1", PacketStatus.LOST, reason=None)])]).lost_by_reason == {"loss": 1}


def documented_fields(name: str) -> list[str]:
    """The fields docs/DESIGN.md's schema lists for record ``name`` ("the fields of `X`, then ..." expanded)."""
    text = DESIGN.read_text()
    schema = text[text.index("<!-- schema"):text.index("<!-- /schema -->")]
    match = re.search(rf"^`{name}`(?: \([^)]*\))?: (.*?)(?:\n\n|\Z)", schema, flags=re.S | re.M)
    assert match, f"docs/DESIGN.md has no schema paragraph for {name}"
    body = match.group(1)
    inherited = re.match(r"the fields of `(\w+)`, then ", body)
    base = documented_fields(inherited.group(1)) if inherited else []
    body = body[inherited.end():] if inherited else body
    # the field names are the backticked words outside the parentheses of explanation
    return base + re.findall(r"`([a-z_]+)`", re.sub(r"\([^)]*\)", "", body))


@pytest.mark.parametrize("record", [FrameRow, RxEntry, TxRecord, Accumulated, EgoPart, RunSummary, SkippedInput])
def test_docs_design_lists_exactly_the_fields_of_each_record(record):
    assert documented_fields(record.__name__) == [f.name for f in fields(record)]


def test_readme_output_table_names_every_output_and_field():
    from vogs_cp.agents.launch.launcher import OUTPUTS

    readme = (DESIGN.parents[1] / "README.md").read_text()
    section = readme[readme.index("## What a run does"):readme.index("Common flags")]
    named = set(re.findall(r"`([a-z_<>./]+)`", section))
    for name in OUTPUTS:
        assert name in named or f"{name}/" in section, name
    for record in (FrameRow, RxEntry, TxRecord, Accumulated, RunSummary):
        missing = [f.name for f in fields(record) if f.name not in named]
        assert missing == [], f"README's output table lacks {record.__name__} fields {missing}"
