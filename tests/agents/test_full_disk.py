"""A full disk (/dev/full answers every write with ENOSPC) is one clear error naming the file, and what was
written before stays whole: no half line, no empty summary.json.tmp."""

import os
from dataclasses import fields
from pathlib import Path

import pytest

from vogs_cp.agents.records import OutputError, RunSummary, TxRecord, append_line, read_tx, write_summary

LINE = TxRecord("941", "493", 3, 3, 1000, 10, 12, "f32")


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs Linux's /dev/full")
def test_a_row_that_cannot_be_written_names_the_file():
    with pytest.raises(OutputError, match="cannot write /dev/full: No space left on device"):
        append_line(Path("/dev/full"), LINE)


def test_a_failed_append_cuts_the_file_back_to_its_whole_lines(tmp_path, monkeypatch):
    path = tmp_path / "tx.jsonl"
    append_line(path, LINE)
    before = path.read_bytes()
    real_write = os.write

    def half_then_full(fd, data):
        real_write(fd, data[: len(data) // 2])
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "write", half_then_full)
    with pytest.raises(OutputError, match="No space left on device .its earlier lines are intact"):
        append_line(path, LINE)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert len(read_tx(tmp_path)) == 1


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs Linux's /dev/full")
def test_a_summary_that_cannot_be_written_leaves_no_tmp_file(tmp_path):
    (tmp_path / "summary.json.tmp").symlink_to("/dev/full")
    with pytest.raises(OutputError, match="summary.json: No space left on device"):
        write_summary(tmp_path, _summary())
    assert not (tmp_path / "summary.json.tmp").exists() and not (tmp_path / "summary.json").exists()


def _summary() -> RunSummary:
    """Any RunSummary: every field a placeholder (as test_records' round trip)."""
    return RunSummary(**{f.name: f"v-{f.name}" for f in fields(RunSummary)})
