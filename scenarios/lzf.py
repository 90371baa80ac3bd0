"""LZF decompression (liblzf's format, as PCL writes DATA binary_compressed): a compiled decoder and its oracle.

A stream is a sequence of instructions, each starting with a control byte ``c``:

- ``c < 32``: a literal run, the next ``c + 1`` bytes are copied to the output;
- otherwise a back-reference: length ``c >> 5`` (7 means "7 plus the next byte"), plus 2 bytes, copied
  from ``((c & 31) << 8) + next byte + 1`` bytes back in the output; the source may overlap what is being
  written (offset 1 repeats the last byte).

`lzf_decompress` runs the numba kernel (scenarios/_lzf_numba.py) into a buffer of the size the PCD header
promises; `lzf_decompress_reference` is the plain-Python decoder kept as its test oracle. Both check every
read and write against the buffers' ends and raise the same `LzfError` with the same message for a
corrupt stream (a truncated instruction, a reference before the start, output longer or shorter than
promised), naming the input byte where the failing instruction starts.
"""

from __future__ import annotations

import numpy as np

from vogs_cp.scenarios._lzf_numba import (
    BEFORE_START,
    LENGTH_MISSING,
    LITERAL_PAST_END,
    OFFSET_MISSING,
    OK,
    OUTPUT_TOO_LONG,
    lzf_decode,
)


class LzfError(ValueError):
    """A corrupt LZF stream; the message says what is wrong and at which input byte."""


def _message(status: int, at: int, expected_size: int) -> str:
    what = {
        LITERAL_PAST_END: "literal run goes past the end of the data",
        LENGTH_MISSING: "back-reference length byte is missing",
        OFFSET_MISSING: "back-reference offset byte is missing",
        BEFORE_START: "back-reference points before the start of the data",
        OUTPUT_TOO_LONG: f"data decompresses to more than the {expected_size} bytes the header says",
    }[status]
    return f"LZF {what} (instruction at input byte {at})"


def _short_message(got: int, expected_size: int) -> str:
    return f"LZF data decompressed to {got} bytes, the header says {expected_size}"


def lzf_decompress_array(data: bytes | np.ndarray, expected_size: int) -> np.ndarray:
    """Decompress an LZF stream of known decompressed size -> uint8 [expected_size]; LzfError if corrupt."""
    src = np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) else data
    if expected_size < 0:
        raise LzfError(f"LZF decompressed size must be >= 0, got {expected_size}")
    dst = np.empty(expected_size, dtype=np.uint8)
    status, at, produced = lzf_decode(src, dst)
    if status != OK:
        raise LzfError(_message(int(status), int(at), expected_size))
    if produced != expected_size:
        raise LzfError(_short_message(int(produced), expected_size))
    return dst


def lzf_decompress(data: bytes, expected_size: int) -> bytes:
    """Decompress an LZF stream (liblzf format, as PCL writes it) of known decompressed size (compiled)."""
    return lzf_decompress_array(data, expected_size).tobytes()


def lzf_decompress_reference(data: bytes, expected_size: int) -> bytes:
    """The plain-Python decoder, one instruction at a time: the oracle of `lzf_decompress`."""
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        at, ctrl = i, data[i]
        i += 1
        if ctrl < 32:
            run = ctrl + 1
            if i + run > n:
                raise LzfError(_message(LITERAL_PAST_END, at, expected_size))
            if len(out) + run > expected_size:
                raise LzfError(_message(OUTPUT_TOO_LONG, at, expected_size))
            out += data[i : i + run]
            i += run
            continue
        length = ctrl >> 5
        if length == 7:
            if i >= n:
                raise LzfError(_message(LENGTH_MISSING, at, expected_size))
            length += data[i]
            i += 1
        if i >= n:
            raise LzfError(_message(OFFSET_MISSING, at, expected_size))
        offset = ((ctrl & 0x1F) << 8) + data[i] + 1
        i += 1
        length += 2
        start = len(out) - offset
        if start < 0:
            raise LzfError(_message(BEFORE_START, at, expected_size))
        if len(out) + length > expected_size:
            raise LzfError(_message(OUTPUT_TOO_LONG, at, expected_size))
        for k in range(length):  # byte by byte: an overlapping source repeats the last `offset` bytes
            out.append(out[start + k])
    if len(out) != expected_size:
        raise LzfError(_short_message(len(out), expected_size))
    return bytes(out)
