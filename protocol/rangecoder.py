"""An adaptive binary range coder (the LZMA design): the entropy coder of the ``compact`` codec.

Each binary decision is coded with an adaptive probability ``p`` of a 0 bit, in units of
2^-PROB_BITS, that moves towards every bit it codes by 1 / 2^ADAPT_SHIFT of the distance. Such
models learn within tens of symbols, which is what packets of a few hundred Gaussians need (zstd
spends a Huffman table of up to a hundred bytes on every plane of such a packet). Multi-bit values
are coded MSB first through a binary tree of probabilities (``enc_tree``: the context of bit j is
the bits above it), or as direct bits of probability 1/2 (``enc_direct``: for bits that carry no
pattern, up to 16 at a time: the range is split into 2^c equal parts). p stays inside [15, 4081], so no bit ever costs more than 8.1 bits.

The coder's state is a tuple of ints that every operation takes and returns (numba keeps such
tuples in registers, which makes a binary decision cost a few nanoseconds):

- encoder ``(low, range, cache, cache_size, pos)``; bytes go to ``out[pos]``; a write past the
  end of ``out`` sets pos to -1 and stops writing (the caller then sends the raw layout instead).
- decoder ``(range, code, pos, overrun)``; reads past the end of the input count in ``overrun``
  and read as 0, so no input can make the decoder read outside its buffer.

The encoder emits exactly as many bytes as the decoder reads (5 at start, one per normalisation),
and the first one is always 0: ``dec_finished`` checks both. ``ReferenceEncoder`` and
``ReferenceDecoder`` below are the same coder in plain Python, the oracle of the tests.

The kernels are inlined into their callers (``compact``'s), which numba caches under the callers'
own files: after editing this module, delete the ``*.nbi`` / ``*.nbc`` files of ``__pycache__``
beside those callers, or they keep running the old coder (numba does not track the dependency).
"""

from __future__ import annotations

import numba
import numpy as np

PROB_BITS = 12
PROB_ONE = 1 << PROB_BITS
PROB_INIT = PROB_ONE // 2
ADAPT_SHIFT = 4
DIRECT_CHUNK = 16  # direct bits coded at once: the range stays >= 2^8 before normalising
_TOP = 1 << 24
_MASK32 = 0xFFFFFFFF


def new_probs(n: int) -> np.ndarray:
    """n fresh probabilities (uint16, all 1/2: small tables stay in the L1 cache)."""
    return np.full(n, PROB_INIT, dtype=np.uint16)


# ---------------------------------------------------------------------------------------------
# numba kernels


@numba.njit(cache=True, nogil=True, inline="always")
def enc_start():
    """A fresh encoder state (low, range, cache, cache_size, pos)."""
    return (np.int64(0), np.int64(_MASK32), np.int64(0), np.int64(1), np.int64(0))


@numba.njit(cache=True, nogil=True, inline="always")
def _put(out, pos, byte):
    if pos < 0:
        return pos
    if pos >= out.shape[0]:
        return np.int64(-1)
    out[pos] = np.uint8(byte & 0xFF)
    return pos + 1


@numba.njit(cache=True, nogil=True, inline="always")
def _shift_low(s, out):
    low, rng, cache, size, pos = s
    if (low & _MASK32) < 0xFF000000 or (low >> 32) != 0:
        carry = low >> 32
        temp = cache
        while True:
            pos = _put(out, pos, temp + carry)
            temp = 0xFF
            size -= 1
            if size == 0:
                break
        cache = (low >> 24) & 0xFF
    return ((low & 0x00FFFFFF) << 8, rng, cache, size + 1, pos)


@numba.njit(cache=True, nogil=True, inline="always")
def _enc_normalise(s, out):
    while s[1] < _TOP:
        s = _shift_low((s[0], s[1] << 8, s[2], s[3], s[4]), out)
    return s


@numba.njit(cache=True, nogil=True, inline="always")
def _adapt(p, mask):
    # p towards 0 bits (mask 0) or 1 bits (mask -1), written without a branch: a coded bit is as
    # unpredictable as the data, and a mispredicted branch costs more than the arithmetic
    return p + (((PROB_ONE - p) >> ADAPT_SHIFT) & ~mask) - ((p >> ADAPT_SHIFT) & mask)


@numba.njit(cache=True, nogil=True, inline="always")
def enc_bit(s, out, probs, i, bit):
    p = probs[i]
    bound = (s[1] >> PROB_BITS) * p
    mask = -np.int64(bit)
    probs[i] = _adapt(p, mask)
    # bit 0: range = bound; bit 1: low += bound, range -= bound
    return _enc_normalise((s[0] + (bound & mask), bound + ((s[1] - 2 * bound) & mask), s[2], s[3], s[4]), out)


@numba.njit(cache=True, nogil=True, inline="always")
def enc_direct(s, out, value, nbits):
    """The nbits low bits of value, MSB first, each of probability 1/2 (up to 16 at a time)."""
    while nbits > 0:
        c = min(nbits, DIRECT_CHUNK)
        nbits -= c
        rng = s[1] >> c
        s = _enc_normalise((s[0] + rng * ((value >> nbits) & ((1 << c) - 1)), rng, s[2], s[3], s[4]), out)
    return s


@numba.njit(cache=True, nogil=True, inline="always")
def enc_tree(s, out, probs, base, nbits, value):
    """value (nbits wide) through the tree probs[base + 1 .. base + 2^nbits - 1], MSB first."""
    node = 1
    for j in range(nbits - 1, -1, -1):
        bit = (value >> j) & 1
        s = enc_bit(s, out, probs, base + node, bit)
        node = (node << 1) | bit
    return s


@numba.njit(cache=True, nogil=True, inline="always")
def enc_flush(s, out):
    """-> bytes written, or -1 when out was too small."""
    for _ in range(5):
        s = _shift_low(s, out)
    return s[4]


@numba.njit(cache=True, nogil=True, inline="always")
def _get(buf, pos, overrun):
    if pos < buf.shape[0]:
        return np.int64(buf[pos]), pos + 1, overrun
    return np.int64(0), pos + 1, overrun + 1


@numba.njit(cache=True, nogil=True, inline="always")
def dec_start(buf):
    """The decoder state (range, code, pos, overrun) after reading the first 5 bytes."""
    code, pos, overrun = np.int64(0), np.int64(0), np.int64(0)
    for _ in range(5):
        byte, pos, overrun = _get(buf, pos, overrun)
        code = ((code << 8) | byte) & _MASK32
    return (np.int64(_MASK32), code, pos, overrun)


@numba.njit(cache=True, nogil=True, inline="always")
def _dec_normalise(s, buf):
    rng, code, pos, overrun = s
    while rng < _TOP:
        byte, pos, overrun = _get(buf, pos, overrun)
        rng <<= 8
        code = ((code << 8) | byte) & _MASK32
    return (rng, code, pos, overrun)


@numba.njit(cache=True, nogil=True, inline="always")
def dec_bit(s, buf, probs, i):
    """-> (state, bit)."""
    p = probs[i]
    bound = (s[0] >> PROB_BITS) * p
    bit = np.int64(s[1] >= bound)
    mask = -bit
    probs[i] = _adapt(p, mask)
    return _dec_normalise((bound + ((s[0] - 2 * bound) & mask), s[1] - (bound & mask), s[2], s[3]), buf), bit


@numba.njit(cache=True, nogil=True, inline="always")
def dec_direct(s, buf, nbits):
    """-> (state, value)."""
    value = np.int64(0)
    while nbits > 0:
        c = min(nbits, DIRECT_CHUNK)
        nbits -= c
        rng = s[0] >> c
        v = min(s[1] // rng, (1 << c) - 1)  # below 2^c in any stream the encoder wrote
        value = (value << c) | v
        s = _dec_normalise((rng, s[1] - v * rng, s[2], s[3]), buf)
    return s, value


@numba.njit(cache=True, nogil=True, inline="always")
def dec_tree(s, buf, probs, base, nbits):
    """-> (state, value)."""
    node = 1
    for _ in range(nbits):
        s, bit = dec_bit(s, buf, probs, base + node)
        node = (node << 1) | bit
    return s, node - (1 << nbits)


@numba.njit(cache=True, nogil=True, inline="always")
def dec_finished(s, buf) -> bool:
    """True when the decoder read exactly the input and the input starts with its 0 byte."""
    return s[3] == 0 and s[2] == buf.shape[0] and buf.shape[0] >= 5 and buf[0] == 0


# ---------------------------------------------------------------------------------------------
# the same coder in plain Python: the tests' oracle


class ReferenceEncoder:
    """The range encoder in plain Python, one method per operation of the numba kernels."""

    def __init__(self) -> None:
        self.low, self.range, self.cache, self.cache_size = 0, _MASK32, 0, 1
        self.out = bytearray()

    def _shift_low(self) -> None:
        if (self.low & _MASK32) < 0xFF000000 or self.low >> 32:
            carry, temp = self.low >> 32, self.cache
            while True:
                self.out.append((temp + carry) & 0xFF)
                temp = 0xFF
                self.cache_size -= 1
                if self.cache_size == 0:
                    break
            self.cache = (self.low >> 24) & 0xFF
        self.cache_size += 1
        self.low = (self.low & 0x00FFFFFF) << 8

    def _normalise(self) -> None:
        while self.range < _TOP:
            self.range <<= 8
            self._shift_low()

    def bit(self, probs: list[int], i: int, bit: int) -> None:
        bound = (self.range >> PROB_BITS) * probs[i]
        if bit == 0:
            self.range = bound
            probs[i] += (PROB_ONE - probs[i]) >> ADAPT_SHIFT
        else:
            self.low += bound
            self.range -= bound
            probs[i] -= probs[i] >> ADAPT_SHIFT
        self._normalise()

    def direct(self, value: int, nbits: int) -> None:
        while nbits > 0:
            c = min(nbits, DIRECT_CHUNK)
            nbits -= c
            self.range >>= c
            self.low += self.range * ((value >> nbits) & ((1 << c) - 1))
            self._normalise()

    def tree(self, probs: list[int], base: int, nbits: int, value: int) -> None:
        node = 1
        for j in reversed(range(nbits)):
            bit = (value >> j) & 1
            self.bit(probs, base + node, bit)
            node = (node << 1) | bit

    def finish(self) -> bytes:
        for _ in range(5):
            self._shift_low()
        return bytes(self.out)


class ReferenceDecoder:
    def __init__(self, data: bytes) -> None:
        self.data, self.pos, self.range, self.code = data, 0, _MASK32, 0
        for _ in range(5):
            self.code = ((self.code << 8) | self._get()) & _MASK32

    def _get(self) -> int:
        byte = self.data[self.pos] if self.pos < len(self.data) else 0
        self.pos += 1
        return byte

    def _normalise(self) -> None:
        while self.range < _TOP:
            self.range <<= 8
            self.code = ((self.code << 8) | self._get()) & _MASK32

    def bit(self, probs: list[int], i: int) -> int:
        bound = (self.range >> PROB_BITS) * probs[i]
        if self.code < bound:
            self.range = bound
            probs[i] += (PROB_ONE - probs[i]) >> ADAPT_SHIFT
            bit = 0
        else:
            self.range -= bound
            self.code -= bound
            probs[i] -= probs[i] >> ADAPT_SHIFT
            bit = 1
        self._normalise()
        return bit

    def direct(self, nbits: int) -> int:
        value = 0
        while nbits > 0:
            c = min(nbits, DIRECT_CHUNK)
            nbits -= c
            self.range >>= c
            v = min(self.code // self.range, (1 << c) - 1)
            self.code -= v * self.range
            value = (value << c) | v
            self._normalise()
        return value

    def tree(self, probs: list[int], base: int, nbits: int) -> int:
        node = 1
        for _ in range(nbits):
            node = (node << 1) | self.bit(probs, base + node)
        return node - (1 << nbits)
