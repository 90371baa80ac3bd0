"""The compiled LZF decoder (numba, one thread): the kernel behind scenarios.lzf.lzf_decompress.

It writes into a buffer of the promised size and returns a status instead of raising, so the caller
words the error; every read of `src` and write or read of `dst` is checked against their ends first
(bounds checking is off, so these checks are what keeps a corrupt stream inside the buffers).
"""

from __future__ import annotations

import numba
import numpy as np

OK = 0
LITERAL_PAST_END = 1
LENGTH_MISSING = 2
OFFSET_MISSING = 3
BEFORE_START = 4
OUTPUT_TOO_LONG = 5


@numba.njit(cache=True, nogil=True, boundscheck=False)
def lzf_decode(src, dst):
    # src: uint8 [n] (the stream), dst: uint8 [cap] (the output) -> (status, input byte of the failing
    # instruction or n, output bytes written).
    n = src.shape[0]
    cap = dst.shape[0]
    i = 0
    o = 0
    while i < n:
        at = i
        ctrl = np.int64(src[i])
        i += 1
        if ctrl < 32:
            run = ctrl + 1
            if i + run > n:
                return LITERAL_PAST_END, at, o
            if o + run > cap:
                return OUTPUT_TOO_LONG, at, o
            for k in range(run):
                dst[o + k] = src[i + k]
            i += run
            o += run
            continue
        length = ctrl >> 5
        if length == 7:
            if i >= n:
                return LENGTH_MISSING, at, o
            length += np.int64(src[i])
            i += 1
        if i >= n:
            return OFFSET_MISSING, at, o
        offset = ((ctrl & 0x1F) << 8) + np.int64(src[i]) + 1
        i += 1
        length += 2
        start = o - offset
        if start < 0:
            return BEFORE_START, at, o
        if o + length > cap:
            return OUTPUT_TOO_LONG, at, o
        for k in range(length):  # forward, byte by byte: an overlapping source repeats the last bytes
            dst[o + k] = dst[start + k]
        o += length
    return OK, n, o
