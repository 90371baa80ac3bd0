"""Payload codecs of a GaussianPacket: ``f32``, ``f16`` and ``compact``.

Every codec validates what it decodes and what it encodes with the same checks (``fields``): finite
values, means inside the ROI, unit quaternions, scales in [SCALE_MIN_M, SCALE_MAX_M], opacities and
semantics in [0, 1]; any violation raises ``ProtocolError``, so a packet that encodes also decodes.

``f32`` (lossless, 96 payload bytes per Gaussian: the paper's accounting of 24 floats)
    planes means [P,3], scales [P,3], rotations [P,4], opacities [P], semantics [P,13] as float32,
    little-endian; decoded as torch tensors sharing memory with the input buffer (read-only: do not
    write).

``f16`` (48 bytes per Gaussian) the same planes as float16; relative error <= 2^-11 per value
    (means: <= 2^-11 |m|, about 10 mm at 20 m).

``compact`` (18 bytes per Gaussian raw with the defaults, about 11 range-coded on the learned
    encoder's Gaussians) quantised records relative to the packet's ROI, scale range and semantic
    maximum, range-coded: layout, options and error bounds in ``compact``.
"""

from __future__ import annotations

import numpy as np
import torch

from vogs_cp.protocol import compact
from vogs_cp.protocol.errors import ProtocolError
from vogs_cp.protocol.fields import SCALE_MAX_M, SCALE_MIN_M, tensors, validate_fields
from vogs_cp.protocol.names import CODECS, MAX_GAUSSIANS  # noqa: F401 - MAX_GAUSSIANS re-exported
from vogs_cp_core import NUM_CLASSES, Gaussians

__all__ = ["CODECS", "MAX_GAUSSIANS", "SCALE_MAX_M", "SCALE_MIN_M", "bytes_per_gaussian", "check_codec",
           "compact_field_bits", "compact_order", "decode_payload", "encode_payload", "header_params",
           "validate_fields"]  # fmt: skip

_FIELD_WIDTHS = (3, 3, 4, 1, NUM_CLASSES)  # floats per Gaussian in each plane
_FLOAT_BYTES = {"f32": 4, "f16": 2}
_LITTLE_ENDIAN = np.little_endian

compact_order = compact.order
compact_field_bits = compact.field_bits


def check_codec(codec: str, options: dict) -> dict:
    """Validated codec options (defaults filled in for compact)."""
    if codec not in CODECS:
        raise ProtocolError(reason="codec", message=f"codec {codec!r} is not one of {CODECS}")
    if codec == "compact":
        return compact.options(options)
    if options:
        raise ProtocolError(reason="option", message=f"codec {codec} takes no options, got {sorted(options)}")
    return {}


def bytes_per_gaussian(codec: str, **options) -> int:
    """Payload bytes per Gaussian before entropy coding (f32: 96, f16: 48, compact: 18 by default)."""
    opts = check_codec(codec, options)
    if codec == "compact":
        return compact.CompactLayout(opts["top_k"], opts["rotation_bits"]).record_bytes
    return _FLOAT_BYTES[codec] * sum(_FIELD_WIDTHS)


def header_params(codec: str, opts: dict) -> dict:
    """The codec's header fields with placeholder values of their final encoded size."""
    return compact.header_params(opts) if codec == "compact" else {}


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
    out = tensors(fields)
    if codec == "f16":
        out = [t.float() for t in out]
    validate_fields(tuple(t.numpy() for t in out), roi_min, roi_max, codec=codec)
    return Gaussians(*out)


# ---------------------------------------------------------------------------------------------
# entry points used by the envelope


def encode_payload(g: Gaussians, *, codec: str, opts: dict, roi_min, roi_max) -> tuple[dict, list]:
    """-> (codec header parameters, payload as a list of buffers). ``opts`` from ``check_codec``."""
    if codec == "compact":
        return compact.encode(g, opts, roi_min, roi_max)
    return {}, _encode_float(g, codec, roi_min, roi_max)


def decode_payload(
    buf, *, offset: int, length: int, n: int, codec: str, params, roi_min, roi_max
) -> Gaussians:
    """Decode n Gaussians from buf[offset : offset + length]; ``n`` is already bounded."""
    if codec == "compact":
        return compact.decode(memoryview(buf)[offset : offset + length], n, params, roi_min, roi_max)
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
