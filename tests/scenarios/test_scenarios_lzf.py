"""The compiled LZF decoder against its plain-Python oracle: valid streams, random and hand-made corrupt ones."""

from __future__ import annotations

import numpy as np
import opv2v_fixture as fx
import pytest

from vogs_cp.scenarios import LzfError, lzf_decompress, lzf_decompress_reference


def _outcome(decode, data: bytes, size: int):
    try:
        return "ok", decode(data, size)
    except LzfError as exc:
        return "error", str(exc)


def _compressible(rng: np.random.Generator, n: int) -> bytes:
    """Runs, repeats of earlier pieces (near and far) and noise, like float columns of a point cloud."""
    out = bytearray()
    while len(out) < n:
        kind = rng.integers(4)
        if kind == 0:
            out += bytes([int(rng.integers(256))]) * int(rng.integers(1, 300))
        elif kind == 1 and out:
            start = int(rng.integers(max(0, len(out) - 9000), len(out)))
            out += out[start : start + int(rng.integers(3, 270))]
        elif kind == 2:
            out += rng.normal(size=int(rng.integers(1, 20))).astype(np.float32).tobytes()
        else:
            out += rng.integers(0, 256, size=int(rng.integers(1, 40)), dtype=np.uint8).tobytes()
    return bytes(out[:n])


@pytest.mark.parametrize("seed", range(6))
def test_compiled_equals_reference_on_random_compressible_data(seed):
    rng = np.random.default_rng(seed)
    data = _compressible(rng, int(rng.integers(1, 3000)))
    packed = fx.lzf_compress(data)
    assert lzf_decompress_reference(packed, len(data)) == data
    assert lzf_decompress(packed, len(data)) == data


def test_long_overlapping_and_far_references():
    # offset 1 with the longest length (7 + 255 + 2 = 264), and an offset of 8192 (the farthest)
    long_run = b"\x00z" + bytes([7 << 5, 255, 0])
    assert lzf_decompress(long_run, 265) == lzf_decompress_reference(long_run, 265) == b"z" * 265
    head = bytes(range(256)) * 32  # 8192 bytes as literal runs of 32
    literal = b"".join(bytes([31]) + head[k : k + 32] for k in range(0, len(head), 32))
    far = literal + bytes([(1 << 5) | 0x1F, 0xFF])  # length 3, offset (31 << 8) + 255 + 1 = 8192
    assert lzf_decompress(far, 8195) == lzf_decompress_reference(far, 8195) == head + head[:3]


@pytest.mark.parametrize(
    ("stream", "size", "message"),
    [
        (b"\x05ab", 6, "literal run goes past the end of the data (instruction at input byte 0)"),
        (b"\x00a\xe0", 9, "length byte is missing (instruction at input byte 2)"),
        (b"\x00a\x20", 9, "offset byte is missing (instruction at input byte 2)"),
        (b"\x00a\x20\x01", 4, "points before the start of the data (instruction at input byte 2)"),
        (b"\x00a\x40\x00", 3, "more than the 3 bytes the header says (instruction at input byte 2)"),
        (b"\x03abcd", 2, "more than the 2 bytes the header says (instruction at input byte 0)"),
        (b"\x02abc", 4, "decompressed to 3 bytes, the header says 4"),
        (b"", 1, "decompressed to 0 bytes, the header says 1"),
    ],
)
def test_hand_made_corrupt_streams_raise_the_same_error(stream, size, message):
    for decode in (lzf_decompress, lzf_decompress_reference):
        with pytest.raises(LzfError) as info:
            decode(stream, size)
        assert str(info.value).startswith("LZF ") and str(info.value).endswith(message)
    assert _outcome(lzf_decompress, stream, size) == _outcome(lzf_decompress_reference, stream, size)


@pytest.mark.parametrize("seed", range(4))
def test_random_corruptions_agree_and_stay_in_bounds(seed):
    rng = np.random.default_rng(100 + seed)
    data = _compressible(rng, 1500)
    packed = bytearray(fx.lzf_compress(data))
    kinds = {"ok": 0, "error": 0}
    for _ in range(150):
        bad = bytearray(packed)
        for _ in range(int(rng.integers(1, 4))):
            bad[int(rng.integers(len(bad)))] = int(rng.integers(256))
        cut = bytes(bad[: int(rng.integers(1, len(bad) + 1))])
        for stream, size in ((bytes(bad), len(data)), (cut, len(data)), (bytes(bad), len(data) // 2)):
            compiled = _outcome(lzf_decompress, stream, size)
            assert compiled == _outcome(lzf_decompress_reference, stream, size)
            kinds[compiled[0]] += 1
            if compiled[0] == "ok":
                assert len(compiled[1]) == size
    assert kinds["error"] > 0


def test_random_bytes_never_crash():
    rng = np.random.default_rng(7)
    for _ in range(300):
        stream = rng.integers(0, 256, size=int(rng.integers(0, 64)), dtype=np.uint8).tobytes()
        size = int(rng.integers(0, 200))
        assert _outcome(lzf_decompress, stream, size) == _outcome(lzf_decompress_reference, stream, size)
