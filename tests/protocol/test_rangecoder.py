"""The range coder: the numba kernels give the plain-Python reference's bytes, decode what they
encode, read exactly what was written, cost about the ideal code length, and survive any input."""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest

from vogs_cp.protocol import rangecoder as rc

TREE_BASE, TREE_BITS, N_CONTEXTS = 64, 5, 4
N_PROBS = TREE_BASE + N_CONTEXTS * (1 << TREE_BITS)


@numba.njit(cache=True)
def _encode(kinds, values, contexts, out, probs):
    # kind 0: one adaptive bit in context; 1: 7 direct bits; 2: a 5-bit tree in context
    s = rc.enc_start()
    for i in range(kinds.shape[0]):
        if kinds[i] == 0:
            s = rc.enc_bit(s, out, probs, contexts[i], values[i])
        elif kinds[i] == 1:
            s = rc.enc_direct(s, out, values[i], 7)
        else:
            s = rc.enc_tree(s, out, probs, TREE_BASE + contexts[i] * (1 << TREE_BITS), TREE_BITS, values[i])
    return rc.enc_flush(s, out)


@numba.njit(cache=True)
def _decode(kinds, contexts, buf, probs, values):
    s = rc.dec_start(buf)
    for i in range(kinds.shape[0]):
        if kinds[i] == 0:
            s, values[i] = rc.dec_bit(s, buf, probs, contexts[i])
        elif kinds[i] == 1:
            s, values[i] = rc.dec_direct(s, buf, 7)
        else:
            s, values[i] = rc.dec_tree(s, buf, probs, TREE_BASE + contexts[i] * (1 << TREE_BITS), TREE_BITS)
    return rc.dec_finished(s, buf)


def stream(n: int, seed: int, skew: float):
    rng = np.random.default_rng(seed)
    kinds, contexts = rng.integers(0, 3, n), rng.integers(0, N_CONTEXTS, n)
    bits = (rng.random(n) < skew).astype(np.int64)
    tree = np.minimum(rng.geometric(1 - skew * 0.9, n) - 1, 31)
    values = np.where(kinds == 0, bits, np.where(kinds == 1, rng.integers(0, 128, n), tree)).astype(np.int64)
    return kinds, contexts, values


def encode(kinds, contexts, values, capacity: int | None = None) -> int | bytes:
    out = np.zeros(len(kinds) * 2 + 16 if capacity is None else capacity, dtype=np.uint8)
    size = _encode(kinds, values, contexts, out, rc.new_probs(N_PROBS))
    return size if size < 0 else out[:size].tobytes()


def reference(kinds, contexts, values) -> bytes:
    enc, probs = rc.ReferenceEncoder(), [rc.PROB_INIT] * N_PROBS
    for kind, ctx, value in zip(kinds.tolist(), contexts.tolist(), values.tolist()):
        if kind == 0:
            enc.bit(probs, ctx, value)
        elif kind == 1:
            enc.direct(value, 7)
        else:
            enc.tree(probs, TREE_BASE + ctx * (1 << TREE_BITS), TREE_BITS, value)
    return enc.finish()


@pytest.mark.parametrize("seed", range(12))
def test_kernels_match_the_reference_and_round_trip(seed):
    kinds, contexts, values = stream(int(np.random.default_rng(seed).integers(0, 4000)), seed, skew=seed / 12)
    data = encode(kinds, contexts, values)
    assert data == reference(kinds, contexts, values)
    decoded = np.zeros(len(kinds), dtype=np.int64)
    assert _decode(kinds, contexts, np.frombuffer(data, dtype=np.uint8), rc.new_probs(N_PROBS), decoded)
    assert np.array_equal(decoded, values)
    dec, probs = rc.ReferenceDecoder(data), [rc.PROB_INIT] * N_PROBS
    again = [dec.bit(probs, c) if k == 0 else dec.direct(7) if k == 1 else dec.tree(probs, TREE_BASE + c * 32, 5)
             for k, c in zip(kinds.tolist(), contexts.tolist())]  # fmt: skip
    assert again == values.tolist() and dec.pos == len(data)


class CountingEncoder(rc.ReferenceEncoder):
    """Counts carries that ripple through at least one cached 0xFF byte."""

    rippled = 0

    def _shift_low(self) -> None:
        self.rippled += bool(self.low >> 32 and self.cache_size > 1)
        super()._shift_low()


@pytest.mark.parametrize("seed", range(4))
def test_carries_ripple_through_cached_ff_bytes(seed):
    rng = np.random.default_rng(seed)
    n = 40_000
    kinds, contexts = np.zeros(n, dtype=np.int64), rng.integers(0, 2, n)
    values = (rng.random(n) < np.where(contexts == 0, 0.97, 0.5)).astype(np.int64)
    enc, probs = CountingEncoder(), [rc.PROB_INIT] * N_PROBS
    for ctx, value in zip(contexts.tolist(), values.tolist()):
        enc.bit(probs, ctx, value)
    data = encode(kinds, contexts, values)
    assert enc.rippled > 0 and data == enc.finish()
    decoded = np.zeros(n, dtype=np.int64)
    assert _decode(kinds, contexts, np.frombuffer(data, dtype=np.uint8), rc.new_probs(N_PROBS), decoded)
    assert np.array_equal(decoded, values)


def test_size_is_close_to_the_ideal_code_length():
    n = 50_000
    rng = np.random.default_rng(3)
    kinds, contexts = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)
    values = (rng.random(n) < 0.1).astype(np.int64)
    ideal_bytes = n * -(0.1 * math.log2(0.1) + 0.9 * math.log2(0.9)) / 8  # 0.469 bits per bit
    size = len(encode(kinds, contexts, values))
    # models that adapt by 1/16 of each error learn in tens of symbols and pay for it with noise
    assert ideal_bytes <= size <= 1.10 * ideal_bytes
    direct = len(encode(np.ones(n, dtype=np.int64), contexts, rng.integers(0, 128, n)))
    assert direct == pytest.approx(n * 7 / 8, abs=6)  # direct bits cost exactly one bit each


def test_a_full_output_buffer_reports_minus_one():
    kinds, contexts, values = stream(2000, 1, skew=0.5)
    size = len(encode(kinds, contexts, values))
    assert encode(kinds, contexts, values, capacity=size - 1) == -1
    assert isinstance(encode(kinds, contexts, values, capacity=size), bytes)


def test_decoder_never_reads_outside_its_input_and_flags_bad_ends():
    kinds, contexts, values = stream(3000, 2, skew=0.3)
    data = encode(kinds, contexts, values)
    out = np.zeros(len(kinds), dtype=np.int64)
    rng = np.random.default_rng(9)
    for cut in (0, 1, 4, len(data) // 2, len(data) - 1):
        assert not _decode(kinds, contexts, np.frombuffer(data[:cut], dtype=np.uint8), rc.new_probs(N_PROBS), out)
    assert not _decode(kinds, contexts, np.frombuffer(data + b"\0", dtype=np.uint8), rc.new_probs(N_PROBS), out)
    for _ in range(50):  # garbage decodes to garbage within the alphabet, never out of bounds
        junk = rng.integers(0, 256, int(rng.integers(0, 200)), dtype=np.uint8)
        _decode(kinds, contexts, junk, rc.new_probs(N_PROBS), out)
        assert out.min() >= 0 and out.max() < 128
