"""Malformed PCDs: one ScenarioError naming the file (and the ascii line), or PCL's skip of a bad-count line."""

from __future__ import annotations

import logging
import struct

import numpy as np
import opv2v_fixture as fx
import pytest

from vogs_cp.cli import main as cli_main
from vogs_cp.scenarios import ScenarioError, read_pcd

HEADER_LINES = 11  # fx._header writes 11 lines before the data, so the first point is on line 12


def _ascii(path, lines, *, n=None, fields="x y z", size="4 4 4", types="F F F"):
    n = len(lines) if n is None else n
    path.write_text(fx._header(fields, size, types, n, "ascii") + "\n".join(lines) + "\n")
    return path


def test_non_numeric_token_names_file_and_line(tmp_path):
    path = _ascii(tmp_path / "bad.pcd", ["1 2 3", "4 5 6", "7 eight 9"])
    with pytest.raises(ScenarioError) as info:
        read_pcd(path)
    assert str(info.value) == f"{path}: line {HEADER_LINES + 3}: PCD ascii value 'eight' is not a number"


def test_nan_and_inf_are_numbers(tmp_path):
    cloud = read_pcd(_ascii(tmp_path / "c.pcd", ["nan nan nan", "1 -inf 2.5e-1"]))
    assert np.isnan(cloud.points[0]).all() and cloud.points[1].tolist() == [1.0, -np.inf, 0.25]


def test_commas_are_named(tmp_path):
    path = _ascii(tmp_path / "csv.pcd", ["1 2 3", "4,5,6"])
    with pytest.raises(ScenarioError, match=rf"csv\.pcd: line {HEADER_LINES + 2}: PCD ascii values are separated "
                                            "by commas; PCD separates them with spaces"):
        read_pcd(path)


def test_lines_with_a_wrong_count_are_skipped_once_and_nothing_shifts(tmp_path, caplog):
    lines = ["0 0 0", "1 1 1 99", "2 2 2", "3 3", "", "4 4 4"]  # one value too many, one too few, a blank line
    path = _ascii(tmp_path / "skip.pcd", lines, n=5)
    with caplog.at_level(logging.WARNING, logger="vogs_cp.scenarios.pcd"):
        cloud = read_pcd(path)
    assert cloud.points.tolist() == [[0, 0, 0], [2, 2, 2], [4, 4, 4]]  # every point from its own line
    (record,) = [r for r in caplog.records if r.name == "vogs_cp.scenarios.pcd"]
    assert str(path) in record.getMessage() and "skipped 2 ascii line(s)" in record.getMessage()
    assert f"first: line {HEADER_LINES + 2}, 4 values" in record.getMessage()


def test_counted_fields_take_their_count(tmp_path):
    path = tmp_path / "count.pcd"
    header = fx._header("x y z n", "4 4 4 4", "F F F F", 2, "ascii").replace("COUNT 1 1 1 1", "COUNT 1 1 1 2")
    path.write_text(header + "1 2 3 4 5\n6 7 8 9\n")  # the second line lacks one of n's two values
    cloud = read_pcd(path)
    assert cloud.points.tolist() == [[1, 2, 3]] and cloud.fields["n"].tolist() == [[4, 5]]


def test_header_counts_must_be_positive(tmp_path):
    path = tmp_path / "h.pcd"
    path.write_text(fx._header("x y z", "4 4 4", "F F F", 1, "ascii").replace("COUNT 1 1 1", "COUNT 1 0 1") + "1 3\n")
    with pytest.raises(ScenarioError, match=r"h\.pcd: PCD header needs POINTS >= 0 and every COUNT >= 1"):
        read_pcd(path)


def test_fewer_point_lines_than_points(tmp_path):
    path = _ascii(tmp_path / "short.pcd", ["1 2 3", "4 5 6"], n=3)
    with pytest.raises(ScenarioError, match=r"short\.pcd: PCD ascii data holds 2 point lines, the header's POINTS says 3"):
        read_pcd(path)


def test_extra_lines_past_points_are_ignored(tmp_path):
    assert len(read_pcd(_ascii(tmp_path / "long.pcd", ["1 2 3", "4 5 6", "junk"], n=2))) == 2


def _compressed(path, comp_size, raw_size, stream, n=3):
    body = struct.pack("<II", comp_size, raw_size) + stream
    path.write_bytes(fx._header("x y z", "4 4 4", "F F F", n, "binary_compressed").encode() + body)
    return path


def test_binary_compressed_sizes_that_do_not_match(tmp_path):
    raw = np.arange(9, dtype=np.float32).tobytes()  # 3 points, x y z columns
    stream = fx.lzf_compress(raw)
    path = tmp_path / "c.pcd"
    assert read_pcd(_compressed(path, len(stream), len(raw), stream)).points[:, 0].tolist() == [0, 1, 2]
    with pytest.raises(ScenarioError, match=r"c\.pcd: .*size header says \d+ compressed bytes, the file holds \d+"):
        read_pcd(_compressed(path, len(stream), len(raw), stream[:-1]))
    with pytest.raises(ScenarioError, match=r"c\.pcd: .*decompresses to 24 bytes \(size header\), but POINTS 3 .* take 36"):
        read_pcd(_compressed(path, len(stream), 24, stream))
    with pytest.raises(ScenarioError, match=r"c\.pcd: PCD binary_compressed data is corrupt: LZF data decompressed to 36"):
        read_pcd(_compressed(path, len(stream), 48, stream, n=4))
    with pytest.raises(ScenarioError, match=r"c\.pcd: PCD binary_compressed data has no size header"):
        path.write_bytes(fx._header("x y z", "4 4 4", "F F F", 3, "binary_compressed").encode() + b"\x01\x02")
        read_pcd(path)


def test_binary_shorter_than_points(tmp_path):
    path = tmp_path / "b.pcd"
    path.write_bytes(fx._header("x y z", "4 4 4", "F F F", 3, "binary").encode() + b"\x00" * 35)
    with pytest.raises(ScenarioError, match=r"b\.pcd: PCD binary data holds 35 bytes, 3 points need 36"):
        read_pcd(path)


@pytest.mark.parametrize("breakage", ["token", "commas", "short", "lzf"])
def test_inspect_on_a_broken_semantic_pcd_is_one_line_exit_2(mini, capsys, breakage):
    path = mini / "train" / fx.SCENARIO / "641" / f"{fx.TIMESTAMPS[0]}_semantic.pcd"
    if breakage == "token":
        path.write_text(path.read_text().replace("0.15 0.25", "0.15 zero"))
    elif breakage == "commas":
        path.write_text(path.read_text().replace("0.15 0.25", "0.15,0.25"))
    elif breakage == "short":
        lines = path.read_text().splitlines()
        path.write_text("\n".join(lines[:-2]) + "\n")
    else:
        fx.write_binary_compressed(path, fx.EGO_POINTS)
        raw = bytearray(path.read_bytes())
        raw[-3] = 0xFF  # a back-reference into nowhere, or a literal past the end
        path.write_bytes(bytes(raw))
    assert cli_main(["inspect", "--data", str(mini)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(path) in err[0], err
