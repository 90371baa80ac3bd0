"""Payload codecs of a GaussianPacket: ``f32``, ``f16`` and ``compact``.

Every codec writes field planes (all means, then all scales, ...), little-endian, so that a
decoder reads each field as one contiguous array. Decoding validates what it returns: finite
values, means inside the ROI, unit quaternions, scales in [SCALE_MIN_M, SCALE_MAX_M], opacities
and semantics in [0, 1]; any violation raises ``ProtocolError``. The encoder applies the same
checks to the values a receiver will see, so a packet that encodes also decodes.

``f32`` (lossless, 96 payload bytes per Gaussian: the paper's accounting of 24 floats)
    planes means [P,3], scales [P,3], rotations [P,4], opacities [P], semantics [P,13] as float32;
    decoded as torch tensors sharing memory with the input buffer (read-only: do not write).

``f16`` (48 bytes per Gaussian) the same planes as float16; relative error <= 2^-11 per value
    (means: <= 2^-11 |m|, about 10 mm at 20 m).

``compact`` (17 bytes per Gaussian before zstd with the defaults top_k=2, rotation_bits=8)
    A record per Gaussian, stored byte-plane by byte-plane (plane b holds byte b of every record),
    quantised relative to the packet's ROI, then optionally zstd-compressed (``zstd=True``, the
    default): each plane in its own zstd frame, preceded by its uint32 length, so that each plane
    gets its own entropy table (a plane zstd would not shrink travels raw, length == n; the whole
    payload travels raw when that is smaller). Error bounds:

    - means: 3 x uint16 with one step on every axis, step = (largest ROI extent) / 65535, so the
      error is <= step / 2 on every axis (0.31 mm over a 40 m ROI; a shorter axis, e.g. 3.2 m of
      height, uses only the codes up to ceil(extent / step)). With ``sort=True`` (default: when
      zstd is on) the Gaussians are reordered along the Morton curve of the quantised means and
      the 48-bit Morton codes are sent as differences, which zstd compresses; the decoded set is
      then in Morton order, not the input's order (see ``compact_order``).
    - scales: log-quantised to uint8 between the packet's smallest and largest scale: relative
      error <= exp(step / 2) - 1 with step = ln(s_max / s_min) / 255 (1.0 % over [0.01, 1.8] m).
    - rotations: smallest three of the four components with b = ``rotation_bits`` bits each,
      then the 2-bit index of the largest (8 bits: 4 bytes, one byte plane per component). Component
      error <= sqrt(2) / (2^b - 1) / 2; the rotation angle error is <= 4 asin(e / 2) with
      e = sqrt(3 d^2 + (2 sqrt(3/4) sqrt(3) d)^2), d the component bound: 2.3 degrees for b = 7,
      1.1 degrees for b = 8, 0.28 degrees for b = 10.
    - opacities: uint8, error <= 1 / 510.
    - semantics: the ``top_k`` largest channels as 4-bit class indices and uint8 probabilities
      (error <= 1 / 510 each); every other channel decodes as 0 (error <= the k-th largest value).
      Each Gaussian's largest channel survives exactly, up to ties within 1 / 255.

    Encoding and decoding are numba kernels, one pass over the Gaussians each (no Python loop
    over Gaussians); decoding checks every code (Morton range, quantised means inside the ROI,
    rotation code width and norm, class indices, repeats and order) and raises ``ProtocolError``.
"""

from __future__ import annotations

import math
import struct
import threading
import warnings
from dataclasses import dataclass

import numba
import numpy as np
import torch
import zstandard

from vogs_cp.protocol.errors import ProtocolError
from vogs_cp.protocol.names import CODECS
from vogs_cp_core import NUM_CLASSES, Gaussians

SCALE_MIN_M = 1e-4
SCALE_MAX_M = 100.0
MAX_GAUSSIANS = 1 << 21  # bound on n before anything is allocated
_FIELD_WIDTHS = (3, 3, 4, 1, NUM_CLASSES)  # floats per Gaussian in each plane
_FLOAT_BYTES = {"f32": 4, "f16": 2}
_COMPACT_DEFAULTS = {"top_k": 2, "rotation_bits": 8, "zstd": True, "zstd_level": 1, "sort": None}
_INV_SQRT2 = 1.0 / math.sqrt(2.0)
_LITTLE_ENDIAN = np.little_endian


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
        return 6 + 3 + self.rotation_bytes + 1 + self.class_bytes + self.top_k


def compact_options(options: dict) -> dict:
    unknown = set(options) - set(_COMPACT_DEFAULTS)
    if unknown:
        raise ProtocolError(reason="option", message=f"unknown compact codec options {sorted(unknown)}")
    opts = {**_COMPACT_DEFAULTS, **options}
    if not (isinstance(opts["top_k"], int) and 1 <= opts["top_k"] <= NUM_CLASSES):
        raise ProtocolError(
            reason="option",
            message=f"compact top_k must be an int in 1..{NUM_CLASSES}, got {opts['top_k']!r}",
        )
    if not (isinstance(opts["rotation_bits"], int) and 4 <= opts["rotation_bits"] <= 10):
        raise ProtocolError(
            reason="option",
            message=f"compact rotation_bits must be an int in 4..10, got {opts['rotation_bits']!r}",
        )
    opts["zstd"] = bool(opts["zstd"])
    opts["sort"] = opts["zstd"] if opts["sort"] is None else bool(opts["sort"])
    return opts


def check_codec(codec: str, options: dict) -> dict:
    """Validated codec options (defaults filled in for compact)."""
    if codec not in CODECS:
        raise ProtocolError(reason="codec", message=f"codec {codec!r} is not one of {CODECS}")
    if codec == "compact":
        return compact_options(options)
    if options:
        raise ProtocolError(reason="option", message=f"codec {codec} takes no options, got {sorted(options)}")
    return {}


def bytes_per_gaussian(codec: str, **options) -> int:
    """Payload bytes per Gaussian before compression (f32: 96, f16: 48, compact: 16 by default)."""
    opts = check_codec(codec, options)
    if codec == "compact":
        return CompactLayout(opts["top_k"], opts["rotation_bits"]).record_bytes
    return _FLOAT_BYTES[codec] * sum(_FIELD_WIDTHS)


def header_params(codec: str, opts: dict) -> dict:
    """The codec's header fields with placeholder values of their final encoded size."""
    if codec != "compact":
        return {}
    return {
        "top_k": opts["top_k"],
        "rotation_bits": opts["rotation_bits"],
        "zstd": opts["zstd"],
        "sorted": opts["sort"],
        "log_scale_min": 0.0,
        "log_scale_max": 0.0,
    }


# ---------------------------------------------------------------------------------------------
# validation shared by encoder and decoder


def validate_fields(
    fields: tuple[np.ndarray, ...],
    roi_min: tuple[float, float, float],
    roi_max: tuple[float, float, float],
    *,
    codec: str,
) -> None:
    """fields: float32 arrays means [P,3], scales [P,3], rotations [P,4], opacities [P], semantics [P,13].

    The fast path is a few min / max reductions, which NaN poisons, so that it fails on NaN too;
    only a failure pays for finding the reason.
    """
    means, scales, rotations, opacities, semantics = fields
    if len(means) == 0:
        return
    lo, hi = np.asarray(roi_min), np.asarray(roi_max)
    # f16 rounds a mean on the ROI boundary by up to 2^-11 of its magnitude
    rel = 2.0**-10 if codec == "f16" else 1e-6
    tol = np.maximum(np.abs(lo), np.abs(hi)) * rel + 1e-5
    norm_tol = 4e-3 if codec == "f16" else 1e-3
    sq = np.einsum("ij,ij->i", rotations, rotations)  # [P], squared norms
    ok = (
        (means.min(axis=0) >= lo - tol).all()
        and (means.max(axis=0) <= hi + tol).all()
        and SCALE_MIN_M <= scales.min() <= scales.max() <= SCALE_MAX_M
        and (1 - norm_tol) ** 2 <= sq.min() <= sq.max() <= (1 + norm_tol) ** 2
        and 0.0 <= opacities.min() <= opacities.max() <= 1.0
        and 0.0 <= semantics.min() <= semantics.max() <= 1.0
    )
    if not ok:
        _diagnose(fields, roi_min, roi_max, tol, norm_tol)


def _diagnose(fields, roi_min, roi_max, tol, norm_tol) -> None:
    means, scales, rotations, opacities, semantics = fields
    for name, arr in zip(("means", "scales", "rotations", "opacities", "semantics"), fields):
        if not np.isfinite(arr).all():
            raise ProtocolError(reason="nonfinite", message=f"Gaussian {name} hold non-finite values")
    outside = ((means < np.asarray(roi_min) - tol) | (means > np.asarray(roi_max) + tol)).any(axis=1)
    if outside.any():
        i = int(np.argmax(outside))
        raise ProtocolError(
            reason="roi",
            message=f"Gaussian {i} mean {means[i].tolist()} lies outside the ROI {roi_min}..{roi_max}",
        )
    if (scales < SCALE_MIN_M).any() or (scales > SCALE_MAX_M).any():
        raise ProtocolError(
            reason="scale",
            message=f"Gaussian scales span [{scales.min():.3g}, {scales.max():.3g}] m, outside [{SCALE_MIN_M}, {SCALE_MAX_M}]",
        )
    norms = np.sqrt((rotations.astype(np.float64) ** 2).sum(axis=1))
    if (np.abs(norms - 1.0) > norm_tol).any():
        raise ProtocolError(
            reason="rotation",
            message=f"Gaussian rotations are not unit quaternions (norm up to {norms.max():.4g})",
        )
    if (opacities < 0).any() or (opacities > 1).any():
        raise ProtocolError(reason="opacity", message="Gaussian opacities must lie in [0, 1]")
    raise ProtocolError(reason="semantics", message="Gaussian semantics must lie in [0, 1]")


def _fields_numpy(g: Gaussians) -> tuple[np.ndarray, ...]:
    return tuple(np.ascontiguousarray(t.detach().to("cpu", torch.float32).numpy()) for t in g.as_tuple())


def _tensors(fields) -> list[torch.Tensor]:
    """Zero-copy tensors of numpy arrays; views of the received bytes are read-only by design, which
    torch warns about (the warning is silenced here only, not for the process)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
        return [torch.from_numpy(a) for a in fields]


def _to_gaussians(fields: tuple[np.ndarray, ...]) -> Gaussians:
    return Gaussians(*_tensors(fields))


# ---------------------------------------------------------------------------------------------
# f32 / f16


def _encode_float(g: Gaussians, codec: str, roi_min, roi_max) -> list:
    """-> the payload as a list of buffers (the envelope joins them in one copy)."""
    dtype = torch.float32 if codec == "f32" else torch.float16
    fields = tuple(t.detach().to("cpu", dtype).contiguous() for t in g.as_tuple())
    seen = fields if codec == "f32" else tuple(t.float() for t in fields)
    validate_fields(tuple(t.numpy() for t in seen), roi_min, roi_max, codec=codec)
    if not _LITTLE_ENDIAN:
        return [t.numpy().astype(t.numpy().dtype.newbyteorder("<")).tobytes() for t in fields]
    return [t.numpy().reshape(-1).view(np.uint8) for t in fields]


def _decode_float(buf, offset: int, n: int, codec: str, roi_min, roi_max) -> Gaussians:
    dtype = np.dtype("<f4") if codec == "f32" else np.dtype("<f2")
    fields = []
    for width in _FIELD_WIDTHS:
        arr = np.frombuffer(buf, dtype=dtype, count=n * width, offset=offset)
        offset += n * width * dtype.itemsize
        if not arr.flags.aligned or not dtype.isnative:
            arr = arr.astype(dtype.newbyteorder("="))
        fields.append(arr.reshape(n, width) if width > 1 else arr)
    tensors = _tensors(fields)
    if codec == "f16":
        tensors = [t.float() for t in tensors]
    validate_fields(tuple(t.numpy() for t in tensors), roi_min, roi_max, codec=codec)
    return Gaussians(*tensors)


# ---------------------------------------------------------------------------------------------
# compact
#
# Three numba kernels, each one pass over the Gaussians: _nb_prepare (checks, quantised means,
# Morton codes, log-scale range), _nb_pack (records in byte planes, in sending order) and
# _nb_unpack (records -> float fields, checking every code; a non-zero status names the defect).

_MEAN_LEVELS = 65535.0
_STATUS = {
    1: ("rotation", "compact rotation codes have bits set beyond their width"),
    2: ("rotation", "compact rotation codes do not describe unit quaternions"),
    3: ("semantics", "compact semantic class padding is not zero"),
    4: ("semantics", f"compact semantic class index beyond {NUM_CLASSES - 1}"),
    5: ("semantics", "compact top-k semantic classes repeat within a Gaussian"),
    6: ("semantics", "compact top-k semantic probabilities are not in descending order"),
    7: ("length", "compact Morton differences overflow 48 bits"),
    8: ("roi", "compact quantised means lie outside the ROI"),
}


def mean_step(roi_min, roi_max) -> tuple[float, np.ndarray]:
    """The quantisation step of means (m, the same on every axis) and the largest code per axis [3]."""
    extent = np.asarray(roi_max, dtype=np.float64) - np.asarray(roi_min, dtype=np.float64)
    step = float(extent.max()) / _MEAN_LEVELS
    if not step > 0:
        return 1.0, np.zeros(3, dtype=np.int64)
    return step, np.minimum(np.ceil(extent / step - 1e-9), _MEAN_LEVELS).astype(np.int64)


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
def _nb_prepare(means, scales, rotations, opacities, semantics, sem_bits, lo, hi, tol, norm_tol, step, qmax, bits, k, q, codes, rec):
    # means [P,3], scales [P,3], rotations [P,4], opacities [P], semantics [P,C] float32;
    # sem_bits [P,C] int32 (the semantics' bits), lo, hi, tol [3] float64, qmax [3] int64
    # -> q [P,3] uint16, codes [P] uint64, rec [P, R - 9]
    # uint8 (the records but means and scales, in input order: streaming reads).
    # Returns (ok, smallest scale, largest scale); every comparison is written so that NaN fails it.
    n = means.shape[0]
    smin, smax = np.inf, -np.inf
    ok = True
    r_lo, r_hi = (1.0 - norm_tol) ** 2, (1.0 + norm_tol) ** 2
    top_v = np.empty(k, dtype=np.float32)
    top_c = np.empty(k, dtype=np.int64)
    for i in range(n):
        code = np.uint64(0)
        for a in range(3):
            m = np.float64(means[i, a])
            if not (m >= lo[a] - tol[a] and m <= hi[a] + tol[a]):
                ok = False
            v = _round((m - lo[a]) / step)
            v = min(max(v, 0.0), np.float64(qmax[a])) if v == v else 0.0
            q[i, a] = np.uint16(v)
            code |= _spread(np.uint64(q[i, a])) << np.uint64(a)
            s = np.float64(scales[i, a])
            if not (s >= SCALE_MIN_M and s <= SCALE_MAX_M):
                ok = False
            else:
                smin = min(smin, s)
                smax = max(smax, s)
        codes[i] = code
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
        _record_rest(i, rotations, opacities, semantics, sem_bits, bits, k, rec, top_v, top_c)
    return ok, smin, smax


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _record_rest(i, rotations, opacities, semantics, sem_bits, bits, k, rec, top_v, top_c):
    # row i of rec [P, R - 9] uint8: rotation code bytes, opacity, class nibbles, probabilities.
    levels = (1 << bits) - 1
    rot_bytes = (2 + 3 * bits + 7) // 8
    class_bytes = (k + 1) // 2
    n_ch = semantics.shape[1]
    # rotation: smallest three
    big = 0
    best_abs = abs(rotations[i, 0])
    norm = 0.0
    for c in range(4):
        x = np.float64(rotations[i, c])
        norm += x * x
        if abs(rotations[i, c]) > best_abs:
            big, best_abs = c, abs(rotations[i, c])
    scale = (-1.0 if rotations[i, big] < 0 else 1.0) / (math.sqrt(norm) * _INV_SQRT2)
    rcode = np.uint32(big) << np.uint32(3 * bits)  # the index above the three components
    shift = 0
    for c in range(4):
        if c != big:
            x = min(max(np.float64(rotations[i, c]) * scale, -1.0), 1.0)
            rcode |= np.uint32(_round((x + 1.0) * 0.5 * levels)) << np.uint32(shift)
            shift += bits
    for b in range(rot_bytes):
        rec[i, b] = np.uint8((rcode >> np.uint32(8 * b)) & np.uint32(0xFF))
    col = rot_bytes
    rec[i, col] = np.uint8(_round(np.float64(opacities[i]) * 255.0))
    col += 1
    # top k in one pass: a channel enters the descending list only when strictly larger, so
    # ties keep the lower channel first
    if k <= 2:  # branch-free (the default): keys (value bits, 15 - channel) order as (value, -channel),
        # since float32 bits of values >= 0 order as the values (-0.0 counted as 0)
        m1 = (np.int64(max(sem_bits[i, 0], 0)) << 4) | 15
        m2 = np.int64(-1)
        for c in range(1, n_ch):
            key = (np.int64(max(sem_bits[i, c], 0)) << 4) | (15 - c)
            m2 = max(m2, min(m1, key))
            m1 = max(m1, key)
        c1, c2 = 15 - (m1 & 15), 15 - (m2 & 15)
        rec[i, col] = np.uint8(c1 | (c2 << 4)) if k == 2 else np.uint8(c1)
        rec[i, col + 1] = np.uint8(_round(np.float64(semantics[i, c1]) * 255.0))
        if k == 2:
            rec[i, col + 2] = np.uint8(_round(np.float64(semantics[i, c2]) * 255.0))
        return
    for c in range(class_bytes):
        rec[i, col + c] = 0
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
    for t in range(k):
        rec[i, col + t // 2] |= np.uint8(top_c[t] << (4 * (t % 2)))
        rec[i, col + class_bytes + t] = np.uint8(_round(np.float64(top_v[t]) * 255.0))


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _nb_planes(order, q, codes, scales, bounds, rec, sort, planes):
    # order [P] int64, q [P,3] uint16, codes [P] uint64, scales [P,3] float32, rec [P, R - 9] uint8
    # -> planes [R, P] uint8 in sending order; sorted: the means as differences of consecutive
    # Morton codes. A scale's code is the number of bounds [255] (increasing: the log-space
    # midpoints between codes) below it, found by a binary search: log-rounding without a log.
    n, width = rec.shape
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
            s = np.float64(scales[j, a])
            v = 0
            for half in (128, 64, 32, 16, 8, 4, 2, 1):
                if v + half <= 255 and s > bounds[v + half - 1]:
                    v += half
            planes[6 + a, i] = np.uint8(v)
        for b in range(width):
            planes[9 + b, i] = rec[j, b]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _nb_unpack(planes, lo, hi, step, qmax, scale_of, bits, k, sort, means, scales, rotations, opacities, semantics):
    # planes [R, P] uint8 -> means [P,3], scales [P,3], rotations [P,4], opacities [P], semantics [P,C]
    # float32 (semantics zeroed by the caller); scale_of [256] float32, the scale of each code.
    # Returns 0, or the first defect's code (see _STATUS).
    n = planes.shape[1]
    levels = (1 << bits) - 1
    rot_bytes = (2 + 3 * bits + 7) // 8
    class_bytes = (k + 1) // 2
    total = np.uint64(0)
    limit = np.uint64(1 << 48)
    for i in range(n):
        if sort:
            d = np.uint64(0)
            for b in range(6):
                d |= np.uint64(planes[b, i]) << np.uint64(8 * b)
            total += d
            if total < d or total >= limit:  # a wrap or beyond 48 bits
                return 7
        for a in range(3):
            if sort:
                qa = np.int64(_gather(total >> np.uint64(a)))
            else:
                qa = np.int64(planes[2 * a, i]) | (np.int64(planes[2 * a + 1, i]) << 8)
            if qa > qmax[a]:
                return 8
            means[i, a] = np.float32(min(lo[a] + qa * step, hi[a]))
            scales[i, a] = scale_of[planes[6 + a, i]]
        rcode = np.uint32(0)
        for b in range(rot_bytes):
            rcode |= np.uint32(planes[9 + b, i]) << np.uint32(8 * b)
        if rcode >> np.uint32(2 + 3 * bits):
            return 1
        big = np.int64(rcode >> np.uint32(3 * bits))
        s0 = (np.float64(rcode & np.uint32(levels)) / levels * 2.0 - 1.0) * _INV_SQRT2
        s1 = (np.float64((rcode >> np.uint32(bits)) & np.uint32(levels)) / levels * 2.0 - 1.0) * _INV_SQRT2
        s2 = (np.float64((rcode >> np.uint32(2 * bits)) & np.uint32(levels)) / levels * 2.0 - 1.0) * _INV_SQRT2
        sumsq = s0 * s0 + s1 * s1 + s2 * s2
        if sumsq > 0.76:
            return 2
        lg = math.sqrt(1.0 - sumsq)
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
        col = 9 + rot_bytes
        opacities[i] = np.float32(planes[col, i]) / np.float32(255.0)
        col += 1
        if k % 2 == 1 and planes[col + class_bytes - 1, i] >> 4:
            return 3
        prev_p = 256
        for t in range(k):
            cls = (planes[col + t // 2, i] >> (4 * (t % 2))) & 0x0F
            if cls >= semantics.shape[1]:
                return 4
            p = planes[col + class_bytes + t, i]
            if p > prev_p:
                return 6
            prev_p = p
            for u in range(t):
                if cls == ((planes[col + u // 2, i] >> (4 * (u % 2))) & 0x0F):
                    return 5
            semantics[i, cls] = np.float32(p) / np.float32(255.0)
    return 0


def compact_order(means: torch.Tensor | np.ndarray, roi_min, roi_max) -> np.ndarray:
    """The order [P] in which ``compact`` with sort=True sends Gaussians (Morton order of the means)."""
    m = means.detach().cpu().numpy() if isinstance(means, torch.Tensor) else np.asarray(means)
    m = np.ascontiguousarray(m, dtype=np.float32).reshape(-1, 3)
    step, qmax = mean_step(roi_min, roi_max)
    lo, hi = np.asarray(roi_min, dtype=np.float64), np.asarray(roi_max, dtype=np.float64)
    n = len(m)
    q, codes = np.empty((n, 3), dtype=np.uint16), np.empty(n, dtype=np.uint64)
    ones = np.ones((n, 3), dtype=np.float32)
    unit = np.zeros((n, 4), dtype=np.float32)
    unit[:, 0] = 1.0
    sem = np.ones((n, 1), dtype=np.float32)
    _nb_prepare(m, ones, unit, np.ones(n, dtype=np.float32), sem, sem.view(np.int32),
                lo, hi, np.zeros(3), 1e-3, step, qmax, 8, 1, q, codes, np.empty((n, 7), dtype=np.uint8))  # fmt: skip
    return _morton_sort(codes)


_local = threading.local()


def _compressor(level: int) -> zstandard.ZstdCompressor:
    cache = getattr(_local, "compressors", None)
    if cache is None:
        cache = _local.compressors = {}
    if level not in cache:
        cache[level] = zstandard.ZstdCompressor(level=level, write_content_size=True)
    return cache[level]


def _decompressor() -> zstandard.ZstdDecompressor:
    d = getattr(_local, "decompressor", None)
    if d is None:
        d = _local.decompressor = zstandard.ZstdDecompressor()
    return d


def _encode_compact(g: Gaussians, opts: dict, roi_min, roi_max) -> tuple[dict, bytes | list]:
    layout = CompactLayout(opts["top_k"], opts["rotation_bits"])
    means, scales, rotations, opacities, semantics = _fields_numpy(g)
    n = len(means)
    lo, hi = np.asarray(roi_min, dtype=np.float64), np.asarray(roi_max, dtype=np.float64)
    tol = np.maximum(np.abs(lo), np.abs(hi)) * 1e-6 + 1e-5
    step, qmax = mean_step(roi_min, roi_max)
    q, codes = np.empty((n, 3), dtype=np.uint16), np.empty(n, dtype=np.uint64)
    rec = np.empty((n, layout.record_bytes - 9), dtype=np.uint8)
    ok, smin, smax = _nb_prepare(means, scales, rotations, opacities, semantics, semantics.view(np.int32), lo, hi,
                                 tol, 1e-3, step, qmax, layout.rotation_bits, layout.top_k, q, codes, rec)  # fmt: skip
    if not ok:
        _diagnose((means, scales, rotations, opacities, semantics), roi_min, roi_max, tol, 1e-3)
    lmin, lmax = (math.log(smin), math.log(smax)) if n else (0.0, 0.0)
    order = _morton_sort(codes) if opts["sort"] and n else np.arange(n, dtype=np.int64)
    planes = np.empty((layout.record_bytes, n), dtype=np.uint8)
    if lmax > lmin:
        bounds = np.exp(lmin + (np.arange(255) + 0.5) * ((lmax - lmin) / 255.0))  # [255]
    else:
        bounds = np.full(255, np.inf)
    _nb_planes(order, q, codes, scales, bounds, rec, bool(opts["sort"]), planes)
    params = {
        "top_k": layout.top_k,
        "rotation_bits": layout.rotation_bits,
        "zstd": False,
        "sorted": bool(opts["sort"]),
        "log_scale_min": float(lmin),
        "log_scale_max": float(lmax),
    }
    if not (opts["zstd"] and n):
        return params, [planes.reshape(-1)]
    # zstd: each byte plane in its own frame (one entropy table per plane), each preceded by its
    # uint32 length; a plane that zstd would not shrink travels raw (length == n).
    compressor = _compressor(opts["zstd_level"])
    parts: list = []
    total = 0
    for plane in planes:
        packed = compressor.compress(plane.data)
        part = packed if len(packed) < n else plane
        parts.append(struct.pack("<I", len(part)))
        parts.append(part)
        total += 4 + len(part)
    if total >= planes.size:
        return params, [planes.reshape(-1)]
    params["zstd"] = True
    return params, parts


def _morton_sort(codes: np.ndarray) -> np.ndarray:
    """A stable argsort [P] int64 of 48-bit codes [P] uint64."""
    return _nb_radix_order(codes)


@numba.njit(cache=True, nogil=True)
def _nb_radix_order(codes):
    # least significant digit first, four 12-bit digits; a digit all codes share costs one count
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


def _check_compact_params(params: dict) -> tuple[CompactLayout, bool, bool, float, float]:
    expected = {"top_k", "rotation_bits", "zstd", "sorted", "log_scale_min", "log_scale_max"}
    if not isinstance(params, dict) or set(params) != expected:
        raise ProtocolError(
            reason="codec_params", message=f"compact codec parameters must be exactly {sorted(expected)}"
        )
    k, bits = params["top_k"], params["rotation_bits"]
    if type(k) is not int or not 1 <= k <= NUM_CLASSES or type(bits) is not int or not 4 <= bits <= 10:
        raise ProtocolError(
            reason="codec_params", message=f"compact top_k {k!r} or rotation_bits {bits!r} out of range"
        )
    if type(params["zstd"]) is not bool or type(params["sorted"]) is not bool:
        raise ProtocolError(reason="codec_params", message="compact zstd and sorted must be booleans")
    lmin, lmax = params["log_scale_min"], params["log_scale_max"]
    if type(lmin) is not float or type(lmax) is not float:
        raise ProtocolError(reason="codec_params", message="compact log scale range must be floats")
    if not (math.isfinite(lmin) and math.isfinite(lmax)):
        raise ProtocolError(reason="nonfinite", message="compact log scale range is not finite")
    if not (math.log(SCALE_MIN_M) - 1e-9 <= lmin <= lmax <= math.log(SCALE_MAX_M) + 1e-9):
        raise ProtocolError(
            reason="scale", message=f"compact log scale range [{lmin}, {lmax}] is outside the scale limits"
        )
    return CompactLayout(k, bits), params["zstd"], params["sorted"], lmin, lmax


def _decompress_planes(payload, n: int, n_planes: int) -> np.ndarray:
    """The per-plane frames of a zstd compact payload -> planes [R, n] uint8."""
    planes = np.empty((n_planes, n), dtype=np.uint8)
    view = memoryview(payload)
    at = 0
    decompressor = _decompressor()
    for b in range(n_planes):
        if at + 4 > len(view):
            raise ProtocolError(reason="length", message=f"compact payload ends before plane {b}")
        size = int.from_bytes(view[at : at + 4], "little")
        at += 4
        if size > n or at + size > len(view):
            raise ProtocolError(
                reason="length", message=f"compact plane {b} claims {size} bytes, more than it may hold"
            )
        part = view[at : at + size]
        at += size
        if size == n:
            planes[b] = np.frombuffer(part, dtype=np.uint8)
            continue
        try:
            content = zstandard.frame_content_size(part)
        except zstandard.ZstdError as exc:
            raise ProtocolError(reason="zstd", message=f"compact plane {b} is not a zstd frame: {exc}") from exc
        if content != n:
            raise ProtocolError(
                reason="zstd", message=f"zstd frame of plane {b} holds {content} bytes, the count needs {n}"
            )
        try:
            raw = decompressor.decompress(part, max_output_size=n)
        except zstandard.ZstdError as exc:
            raise ProtocolError(reason="zstd", message=f"compact plane {b} does not decompress: {exc}") from exc
        if len(raw) != n:
            raise ProtocolError(reason="zstd", message=f"zstd frame of plane {b} gave {len(raw)} bytes, expected {n}")
        planes[b] = np.frombuffer(raw, dtype=np.uint8)
    if at != len(view):
        raise ProtocolError(reason="length", message=f"compact payload has {len(view) - at} bytes after its planes")
    return planes


def _decode_compact(payload, n: int, params: dict, roi_min, roi_max) -> Gaussians:
    layout, zstd, sort, lmin, lmax = _check_compact_params(params)
    expected = n * layout.record_bytes
    if zstd:
        planes = _decompress_planes(payload, n, layout.record_bytes)
    elif len(payload) != expected:
        raise ProtocolError(
            reason="length",
            message=f"compact payload holds {len(payload)} bytes, {n} Gaussians need {expected}",
        )
    else:
        planes = np.frombuffer(payload, dtype=np.uint8, count=expected).reshape(layout.record_bytes, n)
    lo, hi = np.asarray(roi_min, dtype=np.float64), np.asarray(roi_max, dtype=np.float64)
    step, qmax = mean_step(roi_min, roi_max)
    means, scales = np.empty((n, 3), dtype=np.float32), np.empty((n, 3), dtype=np.float32)
    rotations, opacities = np.empty((n, 4), dtype=np.float32), np.empty(n, dtype=np.float32)
    semantics = np.zeros((n, NUM_CLASSES), dtype=np.float32)
    scale_of = np.exp(lmin + np.arange(256) * ((lmax - lmin) / 255.0))
    scale_of = np.clip(scale_of, SCALE_MIN_M, SCALE_MAX_M).astype(np.float32)
    status = _nb_unpack(planes, lo, hi, step, qmax, scale_of, layout.rotation_bits,
                        layout.top_k, sort, means, scales, rotations, opacities, semantics)  # fmt: skip
    if status:
        reason, message = _STATUS[status]
        raise ProtocolError(reason=reason, message=message)
    fields = (means, scales, rotations, opacities, semantics)
    if n and not (lo <= hi).all():
        validate_fields(fields, roi_min, roi_max, codec="compact")
    return _to_gaussians(fields)


# ---------------------------------------------------------------------------------------------
# entry points used by the envelope


def encode_payload(g: Gaussians, *, codec: str, opts: dict, roi_min, roi_max) -> tuple[dict, list]:
    """-> (codec header parameters, payload as a list of buffers). ``opts`` from ``check_codec``."""
    if codec == "compact":
        return _encode_compact(g, opts, roi_min, roi_max)
    return {}, _encode_float(g, codec, roi_min, roi_max)


def decode_payload(
    buf, *, offset: int, length: int, n: int, codec: str, params, roi_min, roi_max
) -> Gaussians:
    """Decode n Gaussians from buf[offset : offset + length]; ``n`` is already bounded."""
    if codec == "compact":
        return _decode_compact(memoryview(buf)[offset : offset + length], n, params, roi_min, roi_max)
    if params != {}:
        raise ProtocolError(
            reason="codec_params", message=f"codec {codec} takes no parameters, header holds {params!r:.80}"
        )
    expected = n * bytes_per_gaussian(codec)
    if length != expected:
        raise ProtocolError(
            reason="length", message=f"{codec} payload holds {length} bytes, {n} Gaussians need {expected}"
        )
    return _decode_float(buf, offset, n, codec, roi_min, roi_max)
