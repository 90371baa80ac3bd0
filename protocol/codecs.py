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

``compact`` (16 bytes per Gaussian before zstd with the defaults top_k=2, rotation_bits=7)
    A record per Gaussian, stored byte-plane by byte-plane (plane b holds byte b of every record),
    quantised relative to the packet's ROI, then optionally zstd-compressed (``zstd=True``, the
    default; the raw planes are kept when zstd would not shrink them). Error bounds:

    - means: 3 x uint16 over the ROI extent, error <= extent / 65535 / 2 per axis (0.31 mm over
      40 m). With ``sort=True`` (default: when zstd is on) the Gaussians are reordered along the
      Morton curve of the quantised means and the 48-bit Morton codes are sent as differences,
      which zstd compresses; the decoded set is then in Morton order, not the input's order
      (see ``compact_order``).
    - scales: log-quantised to uint8 between the packet's smallest and largest scale: relative
      error <= exp(step / 2) - 1 with step = ln(s_max / s_min) / 255 (1.0 % over [0.01, 1.8] m).
    - rotations: smallest three of the four components with b = ``rotation_bits`` bits each plus
      the 2-bit index of the largest (7 bits: 3 bytes). Component error <= sqrt(2) / (2^b - 1) / 2;
      the rotation angle error is <= 4 asin(e / 2) with e = sqrt(3 d^2 + (2 sqrt(3/4) sqrt(3) d)^2),
      d the component bound: 2.3 degrees for b = 7, 0.28 degrees for b = 10.
    - opacities: uint8, error <= 1 / 510.
    - semantics: the ``top_k`` largest channels as 4-bit class indices and uint8 probabilities
      (error <= 1 / 510 each); every other channel decodes as 0 (error <= the k-th largest value).
      Each Gaussian's largest channel survives exactly, up to ties within 1 / 255.
"""

from __future__ import annotations

import math
import threading
import warnings
from dataclasses import dataclass

import numpy as np
import torch
import zstandard

from vogs_cp.protocol.errors import ProtocolError
from vogs_cp_core import NUM_CLASSES, Gaussians

CODECS = ("f32", "f16", "compact")
SCALE_MIN_M = 1e-4
SCALE_MAX_M = 100.0
MAX_GAUSSIANS = 1 << 21  # bound on n before anything is allocated
_FIELD_WIDTHS = (3, 3, 4, 1, NUM_CLASSES)  # floats per Gaussian in each plane
_FLOAT_BYTES = {"f32": 4, "f16": 2}
_COMPACT_DEFAULTS = {"top_k": 2, "rotation_bits": 7, "zstd": True, "zstd_level": 3, "sort": None}
_INV_SQRT2 = 1.0 / math.sqrt(2.0)
_LITTLE_ENDIAN = np.little_endian

# Decoded f32 tensors share the (immutable) input buffer; torch warns about that once per process.
warnings.filterwarnings("ignore", message="The given NumPy array is not writable", module=__name__)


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


def _to_gaussians(fields: tuple[np.ndarray, ...]) -> Gaussians:
    return Gaussians(*(torch.from_numpy(a) for a in fields))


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
    with warnings.catch_warnings():
        # Zero-copy views of the received bytes are read-only by design; torch warns about that.
        warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
        tensors = [torch.from_numpy(a) for a in fields]
    if codec == "f16":
        tensors = [t.float() for t in tensors]
    validate_fields(tuple(t.numpy() for t in tensors), roi_min, roi_max, codec=codec)
    return Gaussians(*tensors)


# ---------------------------------------------------------------------------------------------
# compact


def _part1by2(v: np.ndarray) -> np.ndarray:
    """Spread the 16 low bits of v (uint64) to every third bit."""
    v = v & np.uint64(0xFFFF)
    v = (v | (v << np.uint64(16))) & np.uint64(0x0000FF0000FF)
    v = (v | (v << np.uint64(8))) & np.uint64(0x00F00F00F00F)
    v = (v | (v << np.uint64(4))) & np.uint64(0x0C30C30C30C3)
    v = (v | (v << np.uint64(2))) & np.uint64(0x249249249249)
    return v


def _compact1by2(v: np.ndarray) -> np.ndarray:
    v = v & np.uint64(0x249249249249)
    v = (v | (v >> np.uint64(2))) & np.uint64(0x0C30C30C30C3)
    v = (v | (v >> np.uint64(4))) & np.uint64(0x00F00F00F00F)
    v = (v | (v >> np.uint64(8))) & np.uint64(0x0000FF0000FF)
    v = (v | (v >> np.uint64(16))) & np.uint64(0xFFFF)
    return v


def _quantise_means(means: np.ndarray, roi_min, roi_max) -> np.ndarray:
    """means [P,3] -> uint16 [P,3] over the ROI."""
    lo, hi = np.asarray(roi_min), np.asarray(roi_max)
    u = np.clip((means.astype(np.float64) - lo) / (hi - lo), 0.0, 1.0)
    return np.rint(u * 65535.0).astype(np.uint16)


def _morton(q: np.ndarray) -> np.ndarray:
    """q uint16 [P,3] -> 48-bit Morton codes uint64 [P]."""
    q = q.astype(np.uint64)
    return _part1by2(q[:, 0]) | (_part1by2(q[:, 1]) << np.uint64(1)) | (_part1by2(q[:, 2]) << np.uint64(2))


def compact_order(means: torch.Tensor | np.ndarray, roi_min, roi_max) -> np.ndarray:
    """The order [P] in which ``compact`` with sort=True sends Gaussians (Morton order of the means)."""
    m = means.detach().cpu().numpy() if isinstance(means, torch.Tensor) else np.asarray(means)
    return _morton_sort(_morton(_quantise_means(m, roi_min, roi_max)))


_local = threading.local()


def _compressor(level: int) -> zstandard.ZstdCompressor:
    cache = getattr(_local, "compressors", None)
    if cache is None:
        cache = _local.compressors = {}
    if level not in cache:
        cache[level] = zstandard.ZstdCompressor(level=level, write_content_size=True)
    return cache[level]


def _encode_compact(g: Gaussians, opts: dict, roi_min, roi_max) -> tuple[dict, bytes]:
    layout = CompactLayout(opts["top_k"], opts["rotation_bits"])
    fields = _fields_numpy(g)
    validate_fields(fields, roi_min, roi_max, codec="compact")
    means, scales, rotations, opacities, semantics = fields
    n = len(means)
    q_means = _quantise_means(means, roi_min, roi_max)  # [P, 3] uint16
    if opts["sort"] and n:
        codes = _morton(q_means)
        order = _morton_sort(codes)
        codes = codes[order]
        means_u64 = np.diff(codes, prepend=np.uint64(0))  # [P], < 2^48
        scales, rotations, opacities, semantics = (
            scales[order],
            rotations[order],
            opacities[order],
            semantics[order],
        )
        mean_bytes = means_u64.astype("<u8").view(np.uint8).reshape(n, 8)[:, :6]
    else:
        mean_bytes = q_means.astype("<u2").view(np.uint8).reshape(n, 6)

    log_s = np.log(scales.astype(np.float64))
    lmin = float(log_s.min()) if n else 0.0
    lmax = float(log_s.max()) if n else 0.0
    span = lmax - lmin
    q_scales = np.rint((log_s - lmin) / span * 255.0) if span > 0 else np.zeros_like(log_s)

    records = np.empty((n, layout.record_bytes), dtype=np.uint8)
    col = 0
    records[:, col : col + 6] = mean_bytes
    col += 6
    records[:, col : col + 3] = q_scales.astype(np.uint8)
    col += 3
    rb = layout.rotation_bytes
    records[:, col : col + rb] = (
        _pack_rotations(rotations, layout.rotation_bits).view(np.uint8).reshape(n, 4)[:, :rb]
    )
    col += rb
    records[:, col] = np.rint(opacities.astype(np.float64) * 255.0).astype(np.uint8)
    col += 1
    k = layout.top_k
    top, probs = _top_k(semantics, k)  # [P, k] each, descending
    nibbles = np.zeros((n, 2 * layout.class_bytes), dtype=np.uint8)
    nibbles[:, :k] = top
    records[:, col : col + layout.class_bytes] = nibbles[:, 0::2] | (nibbles[:, 1::2] << 4)
    col += layout.class_bytes
    records[:, col : col + k] = np.rint(probs.astype(np.float64) * 255.0).astype(np.uint8)

    raw = np.ascontiguousarray(records.T).tobytes()  # byte planes
    use_zstd = False
    payload = raw
    if opts["zstd"] and n:
        packed = _compressor(opts["zstd_level"]).compress(raw)
        if len(packed) < len(raw):
            payload, use_zstd = packed, True
    params = {
        "top_k": k,
        "rotation_bits": layout.rotation_bits,
        "zstd": use_zstd,
        "sorted": bool(opts["sort"]),
        "log_scale_min": lmin,
        "log_scale_max": lmax,
    }
    return params, payload


def _top_k(semantics: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k largest channels [P, k] and their values [P, k], descending, ties to the lower channel."""
    if k > 3:
        top = np.argsort(-semantics, axis=1, kind="stable")[:, :k]
        return top, np.take_along_axis(semantics, top, axis=1)
    work = semantics.copy()
    rows = np.arange(len(work))
    top = np.empty((len(work), k), dtype=np.int64)
    probs = np.empty((len(work), k), dtype=semantics.dtype)
    for j in range(k):
        top[:, j] = work.argmax(axis=1)
        probs[:, j] = work[rows, top[:, j]]
        work[rows, top[:, j]] = -1.0
    return top, probs


def _morton_sort(codes: np.ndarray) -> np.ndarray:
    """A stable argsort of 48-bit codes; below 2^16 items, one sort of (code, index) words."""
    n = len(codes)
    if n > 1 << 16:
        return np.argsort(codes, kind="stable")
    keyed = np.sort((codes << np.uint64(16)) | np.arange(n, dtype=np.uint64))
    return (keyed & np.uint64(0xFFFF)).astype(np.int64)


def _pack_rotations(q: np.ndarray, bits: int) -> np.ndarray:
    """Unit quaternions [P,4] -> smallest-three codes uint32 [P] (little-endian bytes)."""
    q = q.astype(np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    big = np.argmax(np.abs(q), axis=1)  # [P]
    sign = np.where(np.take_along_axis(q, big[:, None], axis=1) < 0, -1.0, 1.0)
    q = q * sign
    others = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])[big]  # [P, 3]
    small = np.take_along_axis(q, others, axis=1)  # [P, 3] in [-1/sqrt2, 1/sqrt2]
    levels = (1 << bits) - 1
    v = np.rint((np.clip(small / _INV_SQRT2, -1.0, 1.0) + 1.0) * 0.5 * levels).astype(np.uint32)
    code = big.astype(np.uint32)
    for i in range(3):
        code |= v[:, i] << np.uint32(2 + i * bits)
    return code.astype("<u4")


def _unpack_rotations(code: np.ndarray, bits: int) -> np.ndarray:
    """Smallest-three codes uint32 [P] -> unit quaternions float32 [P,4] with w >= 0."""
    n = len(code)
    if n and (code >> np.uint32(2 + 3 * bits)).any():
        raise ProtocolError(
            reason="rotation", message="compact rotation codes have bits set beyond their width"
        )
    levels = (1 << bits) - 1
    big = (code & np.uint32(3)).astype(np.int64)
    small = np.stack([(code >> np.uint32(2 + i * bits)) & np.uint32(levels) for i in range(3)], axis=1)
    small = (small.astype(np.float64) / levels * 2.0 - 1.0) * _INV_SQRT2  # [P, 3]
    sumsq = (small**2).sum(axis=1)
    if (sumsq > 0.76).any():
        raise ProtocolError(
            reason="rotation", message="compact rotation codes do not describe unit quaternions"
        )
    q = np.empty((n, 4), dtype=np.float64)
    np.put_along_axis(q, big[:, None], np.sqrt(1.0 - sumsq)[:, None], axis=1)
    others = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])[big]
    np.put_along_axis(q, others, small, axis=1)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q = np.where(q[:, :1] < 0, -q, q)
    return q.astype(np.float32)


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


def _decompress(payload, expected: int) -> bytes:
    try:
        size = zstandard.frame_content_size(payload)
    except zstandard.ZstdError as exc:
        raise ProtocolError(reason="zstd", message=f"compact payload is not a zstd frame: {exc}") from exc
    if size != expected:
        raise ProtocolError(
            reason="zstd", message=f"zstd frame holds {size} bytes, the header's count needs {expected}"
        )
    try:
        raw = zstandard.ZstdDecompressor().decompress(payload, max_output_size=expected)
    except zstandard.ZstdError as exc:
        raise ProtocolError(reason="zstd", message=f"compact payload does not decompress: {exc}") from exc
    if len(raw) != expected:
        raise ProtocolError(reason="zstd", message=f"zstd frame gave {len(raw)} bytes, expected {expected}")
    return raw


def _decode_compact(payload, n: int, params: dict, roi_min, roi_max) -> Gaussians:
    layout, zstd, sort, lmin, lmax = _check_compact_params(params)
    expected = n * layout.record_bytes
    if zstd:
        payload = _decompress(payload, expected)
    elif len(payload) != expected:
        raise ProtocolError(
            reason="length",
            message=f"compact payload holds {len(payload)} bytes, {n} Gaussians need {expected}",
        )
    planes = np.frombuffer(payload, dtype=np.uint8, count=expected).reshape(layout.record_bytes, n)
    col = 0
    if sort:
        deltas = np.zeros(n, dtype=np.uint64)
        for b in range(6):
            deltas |= planes[b].astype(np.uint64) << np.uint64(8 * b)
        codes = np.cumsum(deltas, dtype=np.uint64)
        if n and ((codes[1:] < codes[:-1]).any() or codes[-1] >= np.uint64(1 << 48)):  # a wrap decreases
            raise ProtocolError(reason="length", message="compact Morton differences overflow 48 bits")
        q = np.stack([_compact1by2(codes >> np.uint64(a)) for a in range(3)], axis=1)
    else:
        q = np.stack(
            [
                planes[2 * a].astype(np.uint64) | (planes[2 * a + 1].astype(np.uint64) << np.uint64(8))
                for a in range(3)
            ],
            axis=1,
        )
    lo, hi = np.asarray(roi_min), np.asarray(roi_max)
    means = (lo + q.astype(np.float64) / 65535.0 * (hi - lo)).astype(np.float32)
    col = 6
    step = (lmax - lmin) / 255.0
    scales = np.exp(lmin + planes[col : col + 3].T.astype(np.float64) * step).astype(np.float32)
    col += 3
    rb = layout.rotation_bytes
    code = np.zeros(n, dtype=np.uint32)
    for b in range(rb):
        code |= planes[col + b].astype(np.uint32) << np.uint32(8 * b)
    rotations = _unpack_rotations(code, layout.rotation_bits)
    col += rb
    opacities = (planes[col].astype(np.float32) / np.float32(255.0)).astype(np.float32)
    col += 1
    semantics = _decode_semantics(planes[col : col + layout.class_bytes + layout.top_k], n, layout.top_k)
    fields = (means, scales, rotations, opacities, semantics)
    validate_fields(fields, roi_min, roi_max, codec="compact")
    return _to_gaussians(fields)


def _decode_semantics(planes: np.ndarray, n: int, k: int) -> np.ndarray:
    class_bytes = (k + 1) // 2
    packed = planes[:class_bytes].T  # [P, class_bytes]
    nibbles = np.empty((n, 2 * class_bytes), dtype=np.int64)
    nibbles[:, 0::2] = packed & 0x0F
    nibbles[:, 1::2] = packed >> 4
    classes = nibbles[:, :k]
    if (nibbles[:, k:] != 0).any():
        raise ProtocolError(reason="semantics", message="compact semantic class padding is not zero")
    if (classes >= NUM_CLASSES).any():
        raise ProtocolError(
            reason="semantics", message=f"compact semantic class index beyond {NUM_CLASSES - 1}"
        )
    if k > 1:
        srt = np.sort(classes, axis=1)
        if (srt[:, 1:] == srt[:, :-1]).any():
            raise ProtocolError(
                reason="semantics", message="compact top-k semantic classes repeat within a Gaussian"
            )
    probs = planes[class_bytes : class_bytes + k].T  # [P, k] uint8
    if k > 1 and (probs[:, 1:] > probs[:, :-1]).any():
        raise ProtocolError(
            reason="semantics", message="compact top-k semantic probabilities are not in descending order"
        )
    semantics = np.zeros((n, NUM_CLASSES), dtype=np.float32)
    np.put_along_axis(semantics, classes, probs.astype(np.float32) / np.float32(255.0), axis=1)
    return semantics


# ---------------------------------------------------------------------------------------------
# entry points used by the envelope


def encode_payload(g: Gaussians, *, codec: str, opts: dict, roi_min, roi_max) -> tuple[dict, list]:
    """-> (codec header parameters, payload as a list of buffers). ``opts`` from ``check_codec``."""
    if codec == "compact":
        params, payload = _encode_compact(g, opts, roi_min, roi_max)
        return params, [payload]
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
