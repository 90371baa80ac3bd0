"""PCD parsing: the three DATA forms, both packings of rgb, LZF, and malformed files."""

from __future__ import annotations

import struct

import numpy as np
import opv2v_fixture as fx
import pytest

from vogs_cp.scenarios import LzfError, ScenarioError, lzf_decompress, pack_rgb_float, read_pcd, write_pcd


def test_lzf_literal_and_back_references():
    # "abc", then a back-reference of length 3 at offset 3 -> "abcabc"
    assert lzf_decompress(b"\x02abc" + bytes([1 << 5, 2]), 6) == b"abcabc"
    # "a", then an overlapping reference (length 7, offset 1) repeats it -> eight a's
    assert lzf_decompress(b"\x00a" + bytes([5 << 5, 0]), 8) == b"a" * 8
    # long form: length byte 7 + 10 = 17 + 2 = 19 copied bytes
    assert lzf_decompress(b"\x01xy" + bytes([7 << 5, 10, 1]), 21) == b"xy" * 10 + b"x"


def test_lzf_encoder_of_the_fixture_round_trips():
    data = bytes(range(40)) * 5 + b"\x00" * 300 + b"tail"
    packed = fx.lzf_compress(data)
    assert len(packed) < len(data) // 2
    assert lzf_decompress(packed, len(data)) == data


def test_lzf_corrupt_streams_raise():
    with pytest.raises(LzfError, match="before the start"):
        lzf_decompress(bytes([1 << 5, 5]), 3)
    with pytest.raises(LzfError, match="header says"):
        lzf_decompress(b"\x02abc", 4)


@pytest.mark.parametrize(
    ("writer", "points"),
    [
        (fx.write_ascii_float_rgb, fx.EGO_POINTS),
        (fx.write_binary_uint_rgb, fx.CAV650_POINTS),
        (fx.write_binary_compressed, fx.RSU_POINTS),
        (fx.write_ascii_separate_rgb, fx.FAR_POINTS),
    ],
)
def test_every_form_gives_the_points_and_tags(tmp_path, writer, points):
    path = tmp_path / "cloud.pcd"
    writer(path, points)
    cloud = read_pcd(path)
    expected = np.array([p[:3] for p in points], dtype=np.float32)
    np.testing.assert_array_equal(cloud.points, expected)
    assert cloud.colors[:, 2].tolist() == [p[3] for p in points]


def test_uint_rgb_keeps_red_and_green(tmp_path):
    path = tmp_path / "c.pcd"
    fx.write_binary_uint_rgb(path, fx.CAV650_POINTS)
    assert read_pcd(path).colors[0].tolist() == [7, 3, 10]


def test_writer_round_trip_binary_and_ascii(tmp_path):
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(50, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, size=(50, 3)).astype(np.uint8)
    for data in ("binary", "ascii"):
        path = tmp_path / f"{data}.pcd"
        write_pcd(path, {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "rgb": pack_rgb_float(rgb)}, data=data)
        cloud = read_pcd(path)
        np.testing.assert_array_equal(cloud.points, xyz)
        np.testing.assert_array_equal(cloud.colors, rgb)


def test_open3d_style_float_colours(tmp_path):
    path = tmp_path / "o3d.pcd"
    header = fx._header("x y z r g b", "4 4 4 4 4 4", "F F F F F F", 1, "ascii")
    path.write_text(header + f"1 2 3 0 0 {10 / 255:.6f}\n")
    assert read_pcd(path).colors.tolist() == [[0, 0, 10]]


def test_bad_files_name_the_file(tmp_path):
    path = tmp_path / "bad.pcd"
    path.write_text("VERSION 0.7\nFIELDS x y z\n")
    with pytest.raises(ScenarioError, match=r"bad\.pcd.*no DATA line"):
        read_pcd(path)
    path.write_text(fx._header("x y z", "4 4 4", "F F F", 3, "binary") + "xx")
    with pytest.raises(ScenarioError, match=r"bad\.pcd.*binary data holds 2 bytes"):
        read_pcd(path)
    body = struct.pack("<II", 10, 48) + b"\x1f" + b"abc"
    path.write_bytes(fx._header("x y z rgb", "4 4 4 4", "F F F F", 3, "binary_compressed").encode() + body)
    with pytest.raises(ScenarioError, match=r"bad\.pcd.*size header says 10 compressed bytes, the file holds 4"):
        read_pcd(path)
    body = struct.pack("<II", 4, 48) + b"\x1f" + b"abc"
    path.write_bytes(fx._header("x y z rgb", "4 4 4 4", "F F F F", 3, "binary_compressed").encode() + body)
    with pytest.raises(ScenarioError, match=r"bad\.pcd.*binary_compressed data is corrupt: LZF literal run"):
        read_pcd(path)
    path.write_text(fx._header("a b", "4 4", "F F", 1, "ascii") + "1 2\n")
    with pytest.raises(ScenarioError, match=r"no x, y, z fields"):
        read_pcd(path)
    with pytest.raises(ScenarioError, match=r"missing\.pcd: cannot read"):
        read_pcd(tmp_path / "missing.pcd")
