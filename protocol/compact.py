"""The ``compact`` payload codec, layout 3: quantised records, range-coded.

Every value is quantised relative to the packet (its ROI, its scale range, its semantic maximum),
one record per Gaussian. With ``entropy=True`` (the default) the records are coded by the adaptive
binary range coder of ``rangecoder``, Gaussian after Gaussian, each field with its own adaptive
models (below); the payload travels as raw records instead when that is not smaller. Raw records
are stored byte-plane by byte-plane (plane b holds byte b of every record), R bytes each:
R = 6 + 3 + rotation bytes + 1 + ceil(k / 2) + k + 1 (18 with the defaults top_k=2, rotation_bits=8).

Fields and error bounds:

- means: ``mean_bits`` b per axis (8-16), one step on every axis, step = (largest ROI extent) /
  (2^b - 1), error <= step / 2. By default b is the fewest bits whose error is at most 8 times the
  scale codes' relative error (below) on the packet's smallest scale s_min
  (``MEAN_ERROR_PER_SCALE_ERROR``): at the 3-sigma rim of that smallest Gaussian the mean error then
  moves the density about 2.7 times as much as the scale error does, and less on larger ones. That
  is 13 bits (error 2.4 mm) for the learned encoder's Gaussians (scales 5 cm to 1.6 m), 15 bits
  (0.6 mm) over [0.01, 1.8] m, and 16 bits (0.3 mm) when all scales are equal (a LiDAR fit of
  one cell size, whose scale codes carry no error). With ``sort=True`` (default: as ``entropy``)
  the Gaussians are reordered along the Morton curve of the quantised means and the 3b-bit Morton
  codes travel as differences (raw: 6 bytes; coded: the bit length of the difference, its top 3
  bits below the leading one with adaptive models, the rest as plain bits); the decoded set is
  then in Morton order (``compact_order``). Raw unsorted: uint16 per axis.
- scales: log-quantised to uint8 between the packet's smallest and largest scale: relative
  error <= exp(step / 2) - 1 with step = ln(s_max / s_min) / 255 (1.0 % over [0.01, 1.8] m).
  Coded: scale 1 with models chosen by the top 3 bits of scale 0, scale 2 by those of scale 1.
- rotations: smallest three of the four components with b = ``rotation_bits`` bits each, then
  the 2-bit index of the largest. Component error <= sqrt(2) / (2^b - 1) / 2; the rotation angle
  error is <= 4 asin(e / 2) with e = sqrt(3 d^2 + (2 sqrt(3/4) sqrt(3) d)^2), d the component bound:
  2.3 degrees for b = 7, 1.1 degrees for b = 8, 0.28 degrees for b = 10. Coded: the components with
  models chosen by the index.
- opacities: uint8, error <= 1 / 510.
- semantics (values in [0, 1]: the envelope divides larger ones by their packet maximum): the
  ``top_k`` largest channels as 4-bit class indices (ties to the lower channel); the largest value
  p1 as uint8 (error <= 1 / 510); each further one as its ratio to the decoded one before it,
  p_t = r / 15 * p_(t-1) with 4 bits (``RATIO_BITS``; error <= p_(t-1) / 30 plus that of p_(t-1)); and
  the *floor*, the mean of the channels top-k drops, as its ratio to the decoded p_k (4 bits,
  ``FLOOR_BITS``). Every dropped channel that is non-zero somewhere in the packet decodes as the
  floor (the packet's ``floor_channels``), every other one as 0. A learned encoder's class scores
  are flat (SEMANTIC_SCALE * softplus): decoding the ten dropped channels as 0 removes about half
  of each Gaussian's class mass, which changes the argmax after splatting in one occupied voxel in
  ten; the floor gives that mass back. A top ratio code (15) decodes as (1 - 2^-16) times the value
  before it, so the decoded values descend strictly: each Gaussian's largest channel stays its
  argmax (when it is at least 1 / 510).
  Coded: class t with models chosen by class t - 1, each ratio by the top 3 bits of the code before.

The layout is versioned in the codec's header parameters (``layout``, ``LAYOUT``): layout 2 (top-k
without a floor, zstd per byte plane, 16-bit means; its parameters had no ``layout``) and layout 3
are told apart by it and never decoded as each other.

Encoding and decoding are numba kernels, one pass over the Gaussians each (no Python loop over
Gaussians); decoding checks every code (Morton range, quantised means inside the ROI, rotation
code width and norm, class indices and repeats, that the range coder read exactly the payload)
and raises ``ProtocolError``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from vogs_cp.protocol import rangecoder as rc
from vogs_cp.protocol.errors import ProtocolError
from vogs_cp.protocol.fields import (
    SCALE_MAX_M,
    SCALE_MIN_M,
    diagnose,
    fields_numpy,
    to_gaussians,
    validate_fields,
)
from vogs_cp_core import NUM_CLASSES, Gaussians

DEFAULTS = {"top_k": 2, "rotation_bits": 8, "mean_bits": None, "entropy": True, "sort": None}
LAYOUT = 3
PARAM_KEYS = ("layout", "top_k", "rotation_bits", "mean_bits", "entropy", "sorted", "log_scale_min", "log_scale_max",
              "floor_channels")  # fmt: skip
MEAN_BITS_MIN, MEAN_BITS_MAX = 8, 16
MEAN_ERROR_PER_SCALE_ERROR = 8.0  # the automatic mean error over the scale codes' error (relative to s_min)
RATIO_BITS = 4
TIE_SHRINK = 1.0 - 2.0**-16  # a top ratio code decodes this far below the value before it
FLOOR_BITS = 4
# Every binary decision costs at least log2(4096 / 4081) bits and a record takes more than 60 of
# them: 0.3 bits at least, so a coded payload of L bytes holds fewer than 27 L Gaussians.
MAX_CODED_GAUSSIANS_PER_BYTE = 32
FIELDS = ("means", "scales", "rotations", "opacities", "semantic_classes", "semantic_values", "semantic_floor")
_INV_SQRT2 = 1.0 / math.sqrt(2.0)

# The range coder's probability tables, one flat array: (offset, size) of each model group.
_P_LEN = 0  # bit length of a Morton difference, 6-bit tree
_P_MANT = _P_LEN + 64  # top 3 bits below its leading one, by length: 64 x 8
_P_SCALE = _P_MANT + 64 * 8  # 17 contexts x 256: scale 0; scale 1 by scale 0 >> 5; scale 2 by scale 1 >> 5
_P_ROT_INDEX = _P_SCALE + 17 * 256  # 2-bit tree
_P_ROT = _P_ROT_INDEX + 4  # (index, component) 12 x 2^rotation_bits (10 at most)
_P_OPACITY = _P_ROT + 12 * 1024
_P_CLASS = _P_OPACITY + 256  # 17 contexts x 16: first class; then by the class before + 1
_P_VALUE = _P_CLASS + 17 * 16  # p1, 8-bit tree
_P_RATIO = _P_VALUE + 256  # 8 contexts x 2^RATIO_BITS, by the top 3 bits of the code before
_P_FLOOR = _P_RATIO + (8 << RATIO_BITS)  # 8 contexts x 2^FLOOR_BITS, the same way
_P_TOTAL = _P_FLOOR + (8 << FLOOR_BITS)

_STATUS = {
    1: ("rotation", "compact rotation codes have bits set beyond their width"),
    2: ("rotation", "compact rotation codes do not describe unit quaternions"),
    3: ("semantics", "compact semantic class padding is not zero"),
    4: ("semantics", f"compact semantic class index beyond {NUM_CLASSES - 1}"),
    5: ("semantics", "compact top-k semantic classes repeat within a Gaussian"),
    6: ("semantics", "compact semantic ratio or floor codes exceed their width"),
    7: ("length", "compact Morton differences overflow the Morton code width"),
    8: ("roi", "compact quantised means lie outside the ROI"),
    9: ("length", "compact range-coded payload does not end where its last Gaussian does"),
}


@dataclass(frozen=True)
class CompactLayout:
    top_k: int
    rotation_bits: int

    @property
    def rotation_bytes(self) -> int:
        return (2 + 3 * self.rotation_bits + 7) // 8

    @property
    def class_bytes(self) -> int:
        return (self.top_k + 1) // 2

    @property
    def record_bytes(self) -> int:
        """Bytes of one raw record: means 6, scales 3, rotation, opacity 1, classes, values k, floor 1."""
        return 6 + 3 + self.rotation_bytes + 1 + self.class_bytes + self.top_k + 1

    @property
    def symbols(self) -> int:
        """Columns of a record's symbols: 3 scales, rotation, opacity, k classes, k values, floor."""
        return 6 + 2 * self.top_k


def options(given: dict) -> dict:
    """Validated compact options with the defaults filled in."""
    unknown = set(given) - set(DEFAULTS)
    if unknown:
        raise ProtocolError(reason="option", message=f"unknown compact codec options {sorted(unknown)}")
    opts = {**DEFAULTS, **given}
    if not (type(opts["top_k"]) is int and 1 <= opts["top_k"] <= NUM_CLASSES):
        raise ProtocolError(
            reason="option", message=f"compact top_k must be an int in 1..{NUM_CLASSES}, got {opts['top_k']!r}"
        )
    if not (type(opts["rotation_bits"]) is int and 4 <= opts["rotation_bits"] <= 10):
        raise ProtocolError(
            reason="option", message=f"compact rotation_bits must be an int in 4..10, got {opts['rotation_bits']!r}"
        )
    bits = opts["mean_bits"]
    if bits is not None and not (type(bits) is int and MEAN_BITS_MIN <= bits <= MEAN_BITS_MAX):
        raise ProtocolError(
            reason="option",
            message=f"compact mean_bits must be None or an int in {MEAN_BITS_MIN}..{MEAN_BITS_MAX}, got {bits!r}",
        )
    opts["entropy"] = bool(opts["entropy"])
    opts["sort"] = opts["entropy"] if opts["sort"] is None else bool(opts["sort"])
    return opts


def header_params(opts: dict) -> dict:
    """The codec's header fields, with placeholder values of their final encoded size."""
    return {
        "layout": LAYOUT,
        "top_k": opts["top_k"],
        "rotation_bits": opts["rotation_bits"],
        "mean_bits": MEAN_BITS_MAX,
        "entropy": opts["entropy"],
        "sorted": opts["sort"],
        "log_scale_min": 0.0,
        "log_scale_max": 0.0,
        "floor_channels": bytes(2),
    }


def auto_mean_bits(roi_min, roi_max, smallest_scale_m: float, largest_scale_m: float) -> int:
    """The fewest mean bits whose error stays within MEAN_ERROR_PER_SCALE_ERROR times the scale
    codes' relative error on the smallest scale (16 when the scales are all equal)."""
    extent = float(np.max(np.asarray(roi_max, dtype=np.float64) - np.asarray(roi_min, dtype=np.float64)))
    if not (extent > 0 and 0 < smallest_scale_m < largest_scale_m < math.inf):
        return MEAN_BITS_MAX
    scale_error = math.log(largest_scale_m / smallest_scale_m) / 510.0  # half a log step of the codes
    step = 2.0 * MEAN_ERROR_PER_SCALE_ERROR * scale_error * smallest_scale_m  # the largest allowed
    bits = MEAN_BITS_MIN
    while bits < MEAN_BITS_MAX and extent / ((1 << bits) - 1) > step:
        bits += 1
    return bits


def mean_step(roi_min, roi_max, bits: int = MEAN_BITS_MAX) -> tuple[float, np.ndarray]:
    """The quantisation step of means (m, the same on every axis) and the largest code per axis [3]."""
    levels = float((1 << bits) - 1)
    extent = np.asarray(roi_max, dtype=np.float64) - np.asarray(roi_min, dtype=np.float64)
    step = float(extent.max()) / levels
    if not step > 0:
        return 1.0, np.zeros(3, dtype=np.int64)
    return step, np.minimum(np.ceil(extent / step - 1e-9), levels).astype(np.int64)


# ---------------------------------------------------------------------------------------------
# numba kernels: _nb_check (validity, scale range, channel peaks), _nb_quantise (means, Morton
# codes and every record's symbols), then _nb_pack_raw or _nb_encode_coded in sending order; on
# the way back _nb_unpack_raw or _nb_decode_coded (-> quantised means and symbols, checking
# codes) and _nb_dequantise (-> float fields). A non-zero status names a defect (see _STATUS).


@numba.njit(cache=True, nogil=True, inline="always")
def _round(x):
    """x to the nearest integer, halves up."""
    return math.floor(x + 0.5)


@numba.njit(cache=True, nogil=True)
def _spread(v):
    """The 16 low bits of v (uint64) to every third bit."""
    v = v & np.uint64(0xFFFF)
    v = (v | (v << np.uint64(16))) & np.uint64(0x0000FF0000FF)
    v = (v | (v << np.uint64(8))) & np.uint64(0x00F00F00F00F)
    v = (v | (v << np.uint64(4))) & np.uint64(0x0C30C30C30C3)
    v = (v | (v << np.uint64(2))) & np.uint64(0x249249249249)
    return v


@numba.njit(cache=True, nogil=True)
def _gather(v):
    v = v & np.uint64(0x249249249249)
    v = (v | (v >> np.uint64(2))) & np.uint64(0x0C30C30C30C3)
    v = (v | (v >> np.uint64(4))) & np.uint64(0x00F00F00F00F)
    v = (v | (v >> np.uint64(8))) & np.uint64(0x0000FF0000FF)
    v = (v | (v >> np.uint64(16))) & np.uint64(0xFFFF)
    return v


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _nb_check(means, scales, rotations, opacities, semantics, lo, hi, tol, norm_tol, peak):
    # means [P,3], scales [P,3], rotations [P,4], opacities [P], semantics [P,C] float32; lo, hi,
    # tol [3] float64; peak [C] float64 (zeros) receives each channel's largest value.
    # Returns (ok, smallest scale, largest scale); every comparison is written so that NaN fails it.
    n = means.shape[0]
    smin, smax = np.inf, -np.inf
    ok = True
    r_lo, r_hi = (1.0 - norm_tol) ** 2, (1.0 + norm_tol) ** 2
    for i in range(n):
        for a in range(3):
            m = np.float64(means[i, a])
            if not (m >= lo[a] - tol[a] and m <= hi[a] + tol[a]):
                ok = False
            s = np.float64(scales[i, a])
            if not (s >= SCALE_MIN_M and s <= SCALE_MAX_M):
                ok = False
            else:
                smin = min(smin, s)
                smax = max(smax, s)
        sq = 0.0
        for c in range(4):
            sq += np.float64(rotations[i, c]) * np.float64(rotations[i, c])
        if not (sq >= r_lo and sq <= r_hi):
            ok = False
        o = opacities[i]
        if not (o >= 0.0 and o <= 1.0):
            ok = False
        for c in range(semantics.shape[1]):
            p = semantics[i, c]
            if not (p >= 0.0 and p <= 1.0):
                ok = False
            elif p > peak[c]:
                peak[c] = p
    return ok, smin, smax


@numba.njit(cache=True, nogil=True, inline="always")
def _below(prev, r, levels):
    # the value of ratio code r (of levels) below prev; the top code stays a hair below prev, so
    # decoded values strictly descend (the argmax survives, also after the semantic scale)
    return prev * TIE_SHRINK if r >= levels else r / levels * prev


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _morton(means, i, lo, step, qmax, q):
    # quantised mean of Gaussian i -> q[i] and its Morton code (axis a on bits a, a + 3, ...)
    code = np.uint64(0)
    for a in range(3):
        v = _round((np.float64(means[i, a]) - lo[a]) / step)
        v = min(max(v, 0.0), np.float64(qmax[a]))
        q[i, a] = np.uint16(v)
        code |= _spread(np.uint64(q[i, a])) << np.uint64(a)
    return code


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _nb_morton_codes(means, lo, step, qmax, q, codes):
    for i in range(means.shape[0]):
        codes[i] = _morton(means, i, lo, step, qmax, q)


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _rotation_code(rotations, i, bits):
    # the smallest three components (b bits each, scaled so that the largest is positive), then the
    # 2-bit index of the largest above them
    levels = (1 << bits) - 1
    big = 0
    best_abs = abs(rotations[i, 0])
    norm = 0.0
    for c in range(4):
        x = np.float64(rotations[i, c])
        norm += x * x
        if abs(rotations[i, c]) > best_abs:
            big, best_abs = c, abs(rotations[i, c])
    scale = (-1.0 if rotations[i, big] < 0 else 1.0) / (math.sqrt(norm) * _INV_SQRT2)
    rcode = np.int64(big) << (3 * bits)
    shift = 0
    for c in range(4):
        if c != big:
            x = min(max(np.float64(rotations[i, c]) * scale, -1.0), 1.0)
            rcode |= np.int64(_round((x + 1.0) * 0.5 * levels)) << shift
            shift += bits
    return rcode


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _nb_quantise(means, scales, rotations, opacities, semantics, lo, step, qmax, bounds, bits, k, floor_mask, q,
                 codes, sym):  # fmt: skip
    # -> q [P,3] uint16, codes [P] uint64 (Morton), sym [P, 6 + 2k] int64 (the records' symbols, in
    # input order: scale codes 3, rotation code, opacity, k classes, p1 and k - 1 ratios, floor).
    # bounds [255]: the log-space midpoints between scale codes (a code is the number below it).
    n, n_ch = means.shape[0], semantics.shape[1]
    l_ratio, l_floor = (1 << RATIO_BITS) - 1, (1 << FLOOR_BITS) - 1
    top_v = np.empty(k, dtype=np.float32)
    top_c = np.empty(k, dtype=np.int64)
    in_top = np.zeros(n_ch, dtype=np.bool_)
    for i in range(n):
        codes[i] = _morton(means, i, lo, step, qmax, q)
        for a in range(3):
            s = np.float64(scales[i, a])
            c = 0
            for half in (128, 64, 32, 16, 8, 4, 2, 1):
                if c + half <= 255 and s > bounds[c + half - 1]:
                    c += half
            sym[i, a] = c
        sym[i, 3] = _rotation_code(rotations, i, bits)
        sym[i, 4] = _round(np.float64(opacities[i]) * 255.0)
        # top k in one pass: a channel enters the descending list only when strictly larger, so
        # ties keep the lower channel first (-0.0 compares as 0)
        n_top = 0
        for c in range(n_ch):
            v = semantics[i, c]
            if n_top == k and not v > top_v[k - 1]:
                continue
            at = min(n_top, k - 1)
            while at > 0 and v > top_v[at - 1]:
                top_v[at], top_c[at] = top_v[at - 1], top_c[at - 1]
                at -= 1
            top_v[at], top_c[at] = v, c
            n_top = min(n_top + 1, k)
        col = 5 + k
        v1 = _round(np.float64(top_v[0]) * 255.0)
        sym[i, col] = v1
        ref = v1 / 255.0  # the decoder's value of the channel before, as the decoder computes it
        for t in range(k):
            sym[i, 5 + t] = top_c[t]
            if t > 0:
                r = min(_round(np.float64(top_v[t]) / ref * l_ratio), l_ratio) if ref > 0 else 0
                sym[i, col + t] = r
                ref = _below(ref, r, l_ratio)
        for c in range(n_ch):
            in_top[c] = False
        for t in range(k):
            in_top[top_c[t]] = True
        total, count = 0.0, 0
        for c in range(n_ch):
            if floor_mask[c] and not in_top[c]:
                total += max(np.float64(semantics[i, c]), 0.0)
                count += 1
        f = 0
        if count > 0 and ref > 0:
            f = min(_round(total / count / ref * l_floor), l_floor)
        sym[i, 5 + 2 * k] = f


@numba.njit(cache=True, nogil=True)
def _nb_pack_raw(order, q, codes, sym, bits, k, sort, planes):
    # -> planes [R, P] uint8 in sending order; sorted: the means as differences of consecutive
    # Morton codes (6 bytes), else 3 x uint16.
    n = order.shape[0]
    rot_bytes = (2 + 3 * bits + 7) // 8
    class_bytes = (k + 1) // 2
    prev = np.uint64(0)
    for i in range(n):
        j = order[i]
        if sort:
            d = codes[j] - prev
            prev = codes[j]
            for b in range(6):
                planes[b, i] = np.uint8((d >> np.uint64(8 * b)) & np.uint64(0xFF))
        else:
            for a in range(3):
                planes[2 * a, i] = np.uint8(q[j, a] & 0xFF)
                planes[2 * a + 1, i] = np.uint8(q[j, a] >> 8)
        for a in range(3):
            planes[6 + a, i] = np.uint8(sym[j, a])
        for b in range(rot_bytes):
            planes[9 + b, i] = np.uint8((sym[j, 3] >> (8 * b)) & 0xFF)
        col = 9 + rot_bytes
        planes[col, i] = np.uint8(sym[j, 4])
        col += 1
        for b in range(class_bytes):
            planes[col + b, i] = 0
        for t in range(k):
            planes[col + t // 2, i] |= np.uint8(sym[j, 5 + t] << (4 * (t % 2)))
        col += class_bytes
        for t in range(k + 1):
            planes[col + t, i] = np.uint8(sym[j, 5 + k + t])


@numba.njit(cache=True, nogil=True)
def _nb_unpack_raw(planes, mb, bits, k, sort, qmax, q, sym):
    # planes [R, P] uint8 -> q [P,3] int64, sym [P, 6 + 2k] int64; returns 0 or a status.
    n = planes.shape[1]
    rot_bytes = (2 + 3 * bits + 7) // 8
    class_bytes = (k + 1) // 2
    l_ratio, l_floor = (1 << RATIO_BITS) - 1, (1 << FLOOR_BITS) - 1
    total = np.uint64(0)
    limit = np.uint64(1) << np.uint64(3 * mb)
    for i in range(n):
        if sort:
            d = np.uint64(0)
            for b in range(6):
                d |= np.uint64(planes[b, i]) << np.uint64(8 * b)
            total += d
            if total < d or total >= limit:  # a wrap or beyond the code width
                return 7
        for a in range(3):
            if sort:
                qa = np.int64(_gather(total >> np.uint64(a)))
            else:
                qa = np.int64(planes[2 * a, i]) | (np.int64(planes[2 * a + 1, i]) << 8)
            if qa > qmax[a]:
                return 8
            q[i, a] = qa
            sym[i, a] = planes[6 + a, i]
        rcode = np.int64(0)
        for b in range(rot_bytes):
            rcode |= np.int64(planes[9 + b, i]) << (8 * b)
        if rcode >> (2 + 3 * bits):
            return 1
        sym[i, 3] = rcode
        col = 9 + rot_bytes
        sym[i, 4] = planes[col, i]
        col += 1
        if k % 2 == 1 and planes[col + class_bytes - 1, i] >> 4:
            return 3
        for t in range(k):
            sym[i, 5 + t] = (planes[col + t // 2, i] >> (4 * (t % 2))) & 0x0F
        col += class_bytes
        sym[i, 5 + k] = planes[col, i]
        for t in range(1, k):
            r = planes[col + t, i]
            if r > l_ratio:
                return 6
            sym[i, 5 + k + t] = r
        f = planes[col + k, i]
        if f > l_floor:
            return 6
        sym[i, 5 + 2 * k] = f
    return 0


@numba.njit(cache=True, nogil=True, inline="always")
def _bits(s, out, probs, base, nbits, value, costs, field, measure):
    # value through a tree of adaptive models; with measure, adds its ideal cost to costs[field]
    if measure:
        node = 1
        for j in range(nbits - 1, -1, -1):
            bit = (value >> j) & 1
            p = probs[base + node] / rc.PROB_ONE
            costs[field] -= math.log2(p if bit == 0 else 1.0 - p)
            node = (node << 1) | bit
    return rc.enc_tree(s, out, probs, base, nbits, value)


@numba.njit(cache=True, nogil=True)
def _nb_encode_coded(order, q, codes, sym, mb, bits, k, sort, probs, out, costs, measure):
    # The records in sending order through the range coder -> bytes written to out, or -1 when
    # out is too small. The model of each field is described in the module docstring.
    n = order.shape[0]
    s = rc.enc_start()
    levels = (1 << bits) - 1
    prev = np.uint64(0)
    for i in range(n):
        j = order[i]
        if sort:
            d = np.int64(codes[j] - prev)
            prev = codes[j]
            length = 0
            while (d >> length) > 0:
                length += 1
            s = _bits(s, out, probs, _P_LEN, 6, length, costs, 0, measure)
            if length > 1:  # the top 3 bits below the leading one modelled, the rest plain
                top = min(length - 1, 3)
                s = _bits(s, out, probs, _P_MANT + 8 * length, top, (d >> (length - 1 - top)) & ((1 << top) - 1),
                          costs, 0, measure)  # fmt: skip
                s = rc.enc_direct(s, out, d, length - 1 - top)
                costs[0] += length - 1 - top
        else:
            for a in range(3):
                s = rc.enc_direct(s, out, np.int64(q[j, a]), mb)
            costs[0] += 3.0 * mb
        s0, s1 = sym[j, 0], sym[j, 1]
        s = _bits(s, out, probs, _P_SCALE, 8, s0, costs, 1, measure)
        s = _bits(s, out, probs, _P_SCALE + 256 * (1 + (s0 >> 5)), 8, s1, costs, 1, measure)
        s = _bits(s, out, probs, _P_SCALE + 256 * (9 + (s1 >> 5)), 8, sym[j, 2], costs, 1, measure)
        rcode = sym[j, 3]
        big = rcode >> (3 * bits)
        s = _bits(s, out, probs, _P_ROT_INDEX, 2, big, costs, 2, measure)
        for c in range(3):
            s = _bits(s, out, probs, _P_ROT + ((3 * big + c) << bits), bits, (rcode >> (bits * c)) & levels, costs, 2,
                      measure)  # fmt: skip
        s = _bits(s, out, probs, _P_OPACITY, 8, sym[j, 4], costs, 3, measure)
        ctx = 0
        for t in range(k):
            cls = sym[j, 5 + t]
            s = _bits(s, out, probs, _P_CLASS + 16 * ctx, 4, cls, costs, 4, measure)
            ctx = 1 + cls
        v1 = sym[j, 5 + k]
        s = _bits(s, out, probs, _P_VALUE, 8, v1, costs, 5, measure)
        ctx = v1 >> 5
        for t in range(1, k):
            r = sym[j, 5 + k + t]
            s = _bits(s, out, probs, _P_RATIO + (ctx << RATIO_BITS), RATIO_BITS, r, costs, 5, measure)
            ctx = r >> (RATIO_BITS - 3)
        s = _bits(s, out, probs, _P_FLOOR + (ctx << FLOOR_BITS), FLOOR_BITS, sym[j, 5 + 2 * k], costs, 6, measure)
        if s[4] < 0:
            return -1
    return rc.enc_flush(s, out)


@numba.njit(cache=True, nogil=True)
def _nb_decode_coded(buf, mb, bits, k, sort, qmax, probs, q, sym):
    # buf [L] uint8 -> q [P,3] int64, sym [P, 6 + 2k] int64; returns 0 or a status.
    n = q.shape[0]
    s = rc.dec_start(buf)
    levels = (1 << bits) - 1
    total = np.int64(0)
    limit = np.int64(1) << (3 * mb)
    for i in range(n):
        if sort:
            s, length = rc.dec_tree(s, buf, probs, _P_LEN, 6)
            if length > 3 * mb:
                return 7
            d = np.int64(0)
            if length > 0:
                top = min(length - 1, 3)
                s, high = rc.dec_tree(s, buf, probs, _P_MANT + 8 * length, top)
                s, low = rc.dec_direct(s, buf, length - 1 - top)
                d = (((np.int64(1) << top) | high) << (length - 1 - top)) | low
            total += d
            if total >= limit:
                return 7
            for a in range(3):
                q[i, a] = np.int64(_gather(np.uint64(total) >> np.uint64(a)))
        else:
            for a in range(3):
                s, q[i, a] = rc.dec_direct(s, buf, mb)
        for a in range(3):
            if q[i, a] > qmax[a]:
                return 8
        s, s0 = rc.dec_tree(s, buf, probs, _P_SCALE, 8)
        s, s1 = rc.dec_tree(s, buf, probs, _P_SCALE + 256 * (1 + (s0 >> 5)), 8)
        s, s2 = rc.dec_tree(s, buf, probs, _P_SCALE + 256 * (9 + (s1 >> 5)), 8)
        sym[i, 0], sym[i, 1], sym[i, 2] = s0, s1, s2
        s, big = rc.dec_tree(s, buf, probs, _P_ROT_INDEX, 2)
        rcode = np.int64(big) << (3 * bits)
        for c in range(3):
            s, comp = rc.dec_tree(s, buf, probs, _P_ROT + ((3 * big + c) << bits), bits)
            rcode |= (comp & levels) << (bits * c)
        sym[i, 3] = rcode
        s, sym[i, 4] = rc.dec_tree(s, buf, probs, _P_OPACITY, 8)
        ctx = 0
        for t in range(k):
            s, cls = rc.dec_tree(s, buf, probs, _P_CLASS + 16 * ctx, 4)
            sym[i, 5 + t] = cls
            ctx = 1 + cls
        s, v1 = rc.dec_tree(s, buf, probs, _P_VALUE, 8)
        sym[i, 5 + k] = v1
        ctx = v1 >> 5
        for t in range(1, k):
            s, r = rc.dec_tree(s, buf, probs, _P_RATIO + (ctx << RATIO_BITS), RATIO_BITS)
            sym[i, 5 + k + t] = r
            ctx = r >> (RATIO_BITS - 3)
        s, sym[i, 5 + 2 * k] = rc.dec_tree(s, buf, probs, _P_FLOOR + (ctx << FLOOR_BITS), FLOOR_BITS)
        if s[3] > 8:  # far past the end: a corrupt stream, stop early
            return 9
    if not rc.dec_finished(s, buf):
        return 9
    return 0


@numba.njit(cache=True, nogil=True)
def rotation_sumsq_bound(bits):
    """The largest sum of squares the three smallest components of a unit quaternion decode to with
    ``bits`` bits each: 3 (1/2 + e)^2, each at most 1/2 (all four equal) plus its rounding error
    e = 1 / (sqrt(2) (2^bits - 1)); 0.758 at 8 bits, 0.898 at 4 (below 1: the largest is then real).
    Codes beyond it describe no quaternion."""
    e = _INV_SQRT2 / ((1 << bits) - 1)
    return 3.0 * (0.5 + e) * (0.5 + e) + 1e-9


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _nb_dequantise(q, sym, lo, hi, step, scale_of, bits, k, floor_mask, means, scales, rotations, opacities,
                   semantics):  # fmt: skip
    # q [P,3] int64, sym [P, 6 + 2k] int64 -> float32 fields (semantics zeroed by the caller);
    # scale_of [256] float32, the scale of each code. Returns 0 or a status.
    n, n_ch = q.shape[0], semantics.shape[1]
    levels = (1 << bits) - 1
    max_sumsq = rotation_sumsq_bound(bits)
    l_ratio, l_floor = (1 << RATIO_BITS) - 1, (1 << FLOOR_BITS) - 1
    in_top = np.zeros(n_ch, dtype=np.bool_)
    for i in range(n):
        for a in range(3):
            means[i, a] = np.float32(min(lo[a] + q[i, a] * step, hi[a]))
            scales[i, a] = scale_of[sym[i, a]]
        rcode = sym[i, 3]
        big = rcode >> (3 * bits)
        s0 = (np.float64(rcode & levels) / levels * 2.0 - 1.0) * _INV_SQRT2
        s1 = (np.float64((rcode >> bits) & levels) / levels * 2.0 - 1.0) * _INV_SQRT2
        s2 = (np.float64((rcode >> (2 * bits)) & levels) / levels * 2.0 - 1.0) * _INV_SQRT2
        sumsq = s0 * s0 + s1 * s1 + s2 * s2
        if sumsq > max_sumsq:
            return 2
        lg = math.sqrt(max(1.0 - sumsq, 0.0))
        inv = 1.0 / math.sqrt(sumsq + lg * lg)
        if big == 0:
            c0, c1, c2, c3 = lg, s0, s1, s2
        elif big == 1:
            c0, c1, c2, c3 = s0, lg, s1, s2
        elif big == 2:
            c0, c1, c2, c3 = s0, s1, lg, s2
        else:
            c0, c1, c2, c3 = s0, s1, s2, lg
        if c0 < 0:
            inv = -inv
        rotations[i, 0] = np.float32(c0 * inv)
        rotations[i, 1] = np.float32(c1 * inv)
        rotations[i, 2] = np.float32(c2 * inv)
        rotations[i, 3] = np.float32(c3 * inv)
        opacities[i] = np.float32(sym[i, 4]) / np.float32(255.0)
        for c in range(n_ch):
            in_top[c] = False
        ref = sym[i, 5 + k] / 255.0
        for t in range(k):
            cls = sym[i, 5 + t]
            if cls >= n_ch:
                return 4
            if in_top[cls]:
                return 5
            in_top[cls] = True
            if t > 0:
                r = sym[i, 5 + k + t]
                if r > l_ratio:
                    return 6
                ref = _below(ref, r, l_ratio)
            semantics[i, cls] = np.float32(ref)
        f = sym[i, 5 + 2 * k]
        if f > l_floor:
            return 6
        floor = np.float32(_below(ref, f, l_floor))
        for c in range(n_ch):
            if floor_mask[c] and not in_top[c]:
                semantics[i, c] = floor
    return 0


@numba.njit(cache=True, nogil=True)
def _nb_radix_order(codes):
    # a stable argsort [P] of 48-bit codes [P] uint64: least significant digit first, four 12-bit
    # digits; a digit all codes share costs one count
    n = codes.shape[0]
    order, keys = np.arange(n), codes.copy()
    order_b, keys_b = np.empty(n, dtype=np.int64), np.empty(n, dtype=codes.dtype)
    count = np.empty(4097, dtype=np.int64)
    for p in range(4):
        shift = np.uint64(12 * p)
        count[:] = 0
        for i in range(n):
            count[np.int64((keys[i] >> shift) & np.uint64(0xFFF)) + 1] += 1
        if count.max() == n:
            continue
        for d in range(4096):
            count[d + 1] += count[d]
        for i in range(n):
            d = np.int64((keys[i] >> shift) & np.uint64(0xFFF))
            at = count[d]
            count[d] = at + 1
            order_b[at] = order[i]
            keys_b[at] = keys[i]
        order, order_b = order_b, order
        keys, keys_b = keys_b, keys
    return order


# ---------------------------------------------------------------------------------------------
# encoding and decoding


@dataclass(frozen=True)
class _Quantised:
    """A packet's records before they are laid out: what encoding and measuring share."""

    layout: CompactLayout
    mean_bits: int
    q: np.ndarray  # [P, 3] uint16
    codes: np.ndarray  # [P] uint64
    sym: np.ndarray  # [P, symbols] int64
    order: np.ndarray  # [P] int64, the sending order
    log_scale: tuple[float, float]
    floor_mask: np.ndarray  # [C] bool


def _quantise(g: Gaussians, opts: dict, roi_min, roi_max) -> _Quantised:
    layout = CompactLayout(opts["top_k"], opts["rotation_bits"])
    means, scales, rotations, opacities, semantics = fields = fields_numpy(g)
    n = len(means)
    lo, hi = np.asarray(roi_min, dtype=np.float64), np.asarray(roi_max, dtype=np.float64)
    tol = np.maximum(np.abs(lo), np.abs(hi)) * 1e-6 + 1e-5
    peak = np.zeros(NUM_CLASSES, dtype=np.float64)
    ok, smin, smax = _nb_check(means, scales, rotations, opacities, semantics, lo, hi, tol, 1e-3, peak)
    if not ok:
        diagnose(fields, roi_min, roi_max, tol, 1e-3)
    mb = opts["mean_bits"] if opts["mean_bits"] is not None else auto_mean_bits(roi_min, roi_max, smin, smax)
    step, qmax = mean_step(roi_min, roi_max, mb)
    lmin, lmax = (math.log(smin), math.log(smax)) if n else (0.0, 0.0)
    if lmax > lmin:
        bounds = np.exp(lmin + (np.arange(255) + 0.5) * ((lmax - lmin) / 255.0))  # [255]
    else:
        bounds = np.full(255, np.inf)
    floor_mask = peak > 0
    q, codes = np.empty((n, 3), dtype=np.uint16), np.empty(n, dtype=np.uint64)
    sym = np.empty((n, layout.symbols), dtype=np.int64)
    _nb_quantise(means, scales, rotations, opacities, semantics, lo, step, qmax, bounds, layout.rotation_bits,
                 layout.top_k, floor_mask, q, codes, sym)  # fmt: skip
    order = _nb_radix_order(codes) if opts["sort"] and n else np.arange(n, dtype=np.int64)
    return _Quantised(layout, mb, q, codes, sym, order, (float(lmin), float(lmax)), floor_mask)


def _mask_bytes(mask: np.ndarray) -> bytes:
    return int(sum(1 << c for c in range(NUM_CLASSES) if mask[c])).to_bytes(2, "little")


def encode(g: Gaussians, opts: dict, roi_min, roi_max) -> tuple[dict, list]:
    """-> (codec header parameters, payload as a list of buffers). ``opts`` from ``options``."""
    rec = _quantise(g, opts, roi_min, roi_max)
    layout, n = rec.layout, len(rec.order)
    params = {
        "layout": LAYOUT,
        "top_k": layout.top_k,
        "rotation_bits": layout.rotation_bits,
        "mean_bits": rec.mean_bits,
        "entropy": False,
        "sorted": bool(opts["sort"]),
        "log_scale_min": rec.log_scale[0],
        "log_scale_max": rec.log_scale[1],
        "floor_channels": _mask_bytes(rec.floor_mask),
    }
    raw_size = n * layout.record_bytes
    if opts["entropy"] and n:
        out = np.empty(raw_size, dtype=np.uint8)  # coded output beyond the raw size is not sent
        size = _nb_encode_coded(rec.order, rec.q, rec.codes, rec.sym, rec.mean_bits, layout.rotation_bits,
                                layout.top_k, bool(opts["sort"]), rc.new_probs(_P_TOTAL), out, np.zeros(len(FIELDS)),
                                False)  # fmt: skip
        if 0 < size < raw_size:
            params["entropy"] = True
            return params, [out[:size]]
    planes = np.empty((layout.record_bytes, n), dtype=np.uint8)
    _nb_pack_raw(rec.order, rec.q, rec.codes, rec.sym, layout.rotation_bits, layout.top_k, bool(opts["sort"]), planes)
    return params, [planes.reshape(-1)]


def field_bits(g: Gaussians, roi_min, roi_max, **given) -> dict[str, float]:
    """What each field costs range-coded: ideal bits per field group over the packet (``FIELDS``);
    the coded payload is within a few bytes of their sum. Semantics above 1 are divided by their
    packet maximum first, as the envelope does."""
    peak = float(g.semantics.max()) if len(g) else 0.0
    if peak > 1.0:
        g = Gaussians(g.means, g.scales, g.rotations, g.opacities, g.semantics / peak)
    opts = options({**given, "entropy": True})
    rec = _quantise(g, opts, roi_min, roi_max)
    costs = np.zeros(len(FIELDS))
    out = np.empty(len(rec.order) * rec.layout.record_bytes * 4 + 64, dtype=np.uint8)
    _nb_encode_coded(rec.order, rec.q, rec.codes, rec.sym, rec.mean_bits, rec.layout.rotation_bits, rec.layout.top_k,
                     bool(opts["sort"]), rc.new_probs(_P_TOTAL), out, costs, True)  # fmt: skip
    return dict(zip(FIELDS, costs.tolist()))


def order(g: Gaussians, roi_min, roi_max, *, mean_bits: int | None = None) -> np.ndarray:
    """The order [P] in which compact with sort=True sends g (Morton order of the quantised means;
    mean_bits None: as the encoder chooses it from g's scales)."""
    means = np.ascontiguousarray(g.means.detach().cpu().numpy(), dtype=np.float32).reshape(-1, 3)
    if mean_bits is None:
        scales = g.scales.detach().cpu().numpy()
        extremes = (float(scales.min()), float(scales.max())) if len(scales) else (math.inf, math.inf)
        mean_bits = auto_mean_bits(roi_min, roi_max, *extremes)
    step, qmax = mean_step(roi_min, roi_max, mean_bits)
    q, codes = np.empty((len(means), 3), dtype=np.uint16), np.empty(len(means), dtype=np.uint64)
    _nb_morton_codes(means, np.asarray(roi_min, dtype=np.float64), step, qmax, q, codes)
    return _nb_radix_order(codes)


def _check_params(params) -> tuple[CompactLayout, bool, bool, int, float, float, np.ndarray]:
    if isinstance(params, dict) and params.get("layout", 2) != LAYOUT:
        raise ProtocolError(
            reason="codec_params",
            message=f"compact layout {params.get('layout', 2)!r} (2 when absent): this build reads layout {LAYOUT}",
        )
    if not isinstance(params, dict) or set(params) != set(PARAM_KEYS):
        raise ProtocolError(
            reason="codec_params", message=f"compact codec parameters must be exactly {sorted(PARAM_KEYS)}"
        )
    k, bits, mb = params["top_k"], params["rotation_bits"], params["mean_bits"]
    if type(k) is not int or not 1 <= k <= NUM_CLASSES or type(bits) is not int or not 4 <= bits <= 10:
        raise ProtocolError(
            reason="codec_params", message=f"compact top_k {k!r} or rotation_bits {bits!r} out of range"
        )
    if type(mb) is not int or not MEAN_BITS_MIN <= mb <= MEAN_BITS_MAX:
        raise ProtocolError(reason="codec_params", message=f"compact mean_bits {mb!r} out of range")
    if type(params["entropy"]) is not bool or type(params["sorted"]) is not bool:
        raise ProtocolError(reason="codec_params", message="compact entropy and sorted must be booleans")
    lmin, lmax = params["log_scale_min"], params["log_scale_max"]
    if type(lmin) is not float or type(lmax) is not float:
        raise ProtocolError(reason="codec_params", message="compact log scale range must be floats")
    if not (math.isfinite(lmin) and math.isfinite(lmax)):
        raise ProtocolError(reason="nonfinite", message="compact log scale range is not finite")
    if not (math.log(SCALE_MIN_M) - 1e-9 <= lmin <= lmax <= math.log(SCALE_MAX_M) + 1e-9):
        raise ProtocolError(
            reason="scale", message=f"compact log scale range [{lmin}, {lmax}] is outside the scale limits"
        )
    mask = params["floor_channels"]
    if type(mask) is not bytes or len(mask) != 2 or int.from_bytes(mask, "little") >> NUM_CLASSES:
        raise ProtocolError(
            reason="codec_params", message=f"compact floor_channels must be 2 bytes of a {NUM_CLASSES}-bit mask"
        )
    value = int.from_bytes(mask, "little")
    floor_mask = np.array([(value >> c) & 1 for c in range(NUM_CLASSES)], dtype=np.bool_)
    return CompactLayout(k, bits), params["entropy"], params["sorted"], mb, lmin, lmax, floor_mask


def decode(payload, n: int, params, roi_min, roi_max) -> Gaussians:
    """Decode n Gaussians from a compact payload (a buffer); ``n`` is already bounded."""
    layout, entropy, sort, mb, lmin, lmax, floor_mask = _check_params(params)
    step, qmax = mean_step(roi_min, roi_max, mb)
    buf = np.frombuffer(payload, dtype=np.uint8)
    if entropy and n > MAX_CODED_GAUSSIANS_PER_BYTE * (len(buf) + 8):
        raise ProtocolError(
            reason="length", message=f"a range-coded compact payload of {len(buf)} bytes cannot hold {n} Gaussians"
        )
    if not entropy and len(buf) != n * layout.record_bytes:
        raise ProtocolError(
            reason="length",
            message=f"compact payload holds {len(buf)} bytes, {n} Gaussians need {n * layout.record_bytes}",
        )
    q, sym = np.empty((n, 3), dtype=np.int64), np.empty((n, layout.symbols), dtype=np.int64)
    if entropy:
        status = _nb_decode_coded(buf, mb, layout.rotation_bits, layout.top_k, sort, qmax, rc.new_probs(_P_TOTAL),
                                  q, sym)  # fmt: skip
    else:
        status = _nb_unpack_raw(buf.reshape(layout.record_bytes, n), mb, layout.rotation_bits, layout.top_k, sort,
                                qmax, q, sym)  # fmt: skip
    lo, hi = np.asarray(roi_min, dtype=np.float64), np.asarray(roi_max, dtype=np.float64)
    means, scales = np.empty((n, 3), dtype=np.float32), np.empty((n, 3), dtype=np.float32)
    rotations, opacities = np.empty((n, 4), dtype=np.float32), np.empty(n, dtype=np.float32)
    semantics = np.zeros((n, NUM_CLASSES), dtype=np.float32)
    if not status:
        scale_of = np.exp(lmin + np.arange(256) * ((lmax - lmin) / 255.0))
        scale_of = np.clip(scale_of, SCALE_MIN_M, SCALE_MAX_M).astype(np.float32)
        status = _nb_dequantise(q, sym, lo, hi, step, scale_of, layout.rotation_bits, layout.top_k, floor_mask,
                                means, scales, rotations, opacities, semantics)  # fmt: skip
    if status:
        reason, message = _STATUS[status]
        raise ProtocolError(reason=reason, message=message)
    fields = (means, scales, rotations, opacities, semantics)
    if n and not (lo <= hi).all():
        validate_fields(fields, roi_min, roi_max, codec="compact")
    return to_gaussians(fields)

