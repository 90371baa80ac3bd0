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

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
import torch

from vogs_cp.protocol import compact
from vogs_cp.protocol.codec_spec import CodecSpec
from vogs_cp.protocol.errors import ProtocolError
from vogs_cp.protocol.fields import SCALE_MAX_M, SCALE_MIN_M, tensors, validate_fields
from vogs_cp.protocol.names import CODECS, MAX_GAUSSIANS  # noqa: F401 - MAX_GAUSSIANS re-exported
from vogs_cp_core import NUM_CLASSES, Gaussians

__all__ = ["CODECS", "MAX_GAUSSIANS", "REGISTRY", "SCALE_MAX_M", "SCALE_MIN_M", "Codec", "CodecSpec",
           "bytes_per_gaussian", "codec_of", "compact_field_bits", "compact_order", "decode_payload", "resolve",
           "validate_fields"]  # fmt: skip

_FIELD_WIDTHS = (3, 3, 4, 1, NUM_CLASSES)  # floats per Gaussian in each plane
_LITTLE_ENDIAN = np.little_endian

compact_order = compact.order
compact_field_bits = compact.field_bits


class Codec(ABC):
    """One payload codec: what every codec does, so no caller picks by name. ``opts``: from ``options``."""

    name: str

    def options(self, given: dict) -> dict:
        """Validated options with the defaults filled in."""
        if given:
            raise ProtocolError(reason="option", message=f"codec {self.name} takes no options, got {sorted(given)}")
        return {}

    @abstractmethod
    def bytes_per_gaussian(self, opts: dict) -> int:
        """Payload bytes per Gaussian before any entropy coding."""

    def sized_by_count(self, opts: dict) -> bool:
        """Whether a packet's size is exactly fixed + n * bytes_per_gaussian (else it depends on the data)."""
        return True

    def header_params(self, opts: dict) -> dict:
        """The codec's header fields with placeholder values of their final encoded size."""
        return {}

    @abstractmethod
    def encode(self, g: Gaussians, opts: dict, roi_min, roi_max) -> tuple[dict, list]:
        """-> (codec header parameters, payload as a list of buffers)."""

    @abstractmethod
    def decode(self, payload: memoryview, n: int, params, roi_min, roi_max) -> Gaussians:
        """n Gaussians (already bounded) from the payload's bytes."""


@dataclass(frozen=True)
class _FloatCodec(Codec):
    """f32 / f16: the five planes as little-endian floats."""

    name: str
    dtype: np.dtype

    def bytes_per_gaussian(self, opts: dict) -> int:
        return self.dtype.itemsize * sum(_FIELD_WIDTHS)

    def encode(self, g: Gaussians, opts: dict, roi_min, roi_max) -> tuple[dict, list]:
        dtype = torch.float32 if self.dtype.itemsize == 4 else torch.float16
        fields = tuple(t.detach().to("cpu", dtype).contiguous() for t in g.as_tuple())
        seen = fields if dtype == torch.float32 else tuple(t.float() for t in fields)
        validate_fields(tuple(t.numpy() for t in seen), roi_min, roi_max, codec=self.name)
        if not _LITTLE_ENDIAN:
            return {}, [t.numpy().astype(t.numpy().dtype.newbyteorder("<")).tobytes() for t in fields]
        return {}, [t.numpy().reshape(-1).view(np.uint8) for t in fields]

    def decode(self, payload: memoryview, n: int, params, roi_min, roi_max) -> Gaussians:
        if params != {}:
            raise ProtocolError(
                reason="codec_params", message=f"codec {self.name} takes no parameters, header holds {params!r:.80}"
            )
        expected = n * self.bytes_per_gaussian({})
        if len(payload) != expected:
            raise ProtocolError(
                reason="length", message=f"{self.name} payload holds {len(payload)} bytes, {n} Gaussians need {expected}"
            )
        fields, offset = [], 0
        for width in _FIELD_WIDTHS:
            arr = np.frombuffer(payload, dtype=self.dtype, count=n * width, offset=offset)
            offset += n * width * self.dtype.itemsize
            if not arr.flags.aligned or not self.dtype.isnative:
                arr = arr.astype(self.dtype.newbyteorder("="))
            fields.append(arr.reshape(n, width) if width > 1 else arr)
        out = tensors(fields)
        if self.dtype.itemsize == 2:
            out = [t.float() for t in out]
        validate_fields(tuple(t.numpy() for t in out), roi_min, roi_max, codec=self.name)
        return Gaussians(*out)


class _CompactCodec(Codec):
    """compact: quantised records, range-coded (protocol.compact)."""

    name = "compact"

    def options(self, given: dict) -> dict:
        return compact.options(given)

    def bytes_per_gaussian(self, opts: dict) -> int:
        return compact.CompactLayout(opts["top_k"], opts["rotation_bits"]).record_bytes

    def sized_by_count(self, opts: dict) -> bool:
        return not opts["entropy"]

    def header_params(self, opts: dict) -> dict:
        return compact.header_params(opts)

    def encode(self, g: Gaussians, opts: dict, roi_min, roi_max) -> tuple[dict, list]:
        return compact.encode(g, opts, roi_min, roi_max)

    def decode(self, payload: memoryview, n: int, params, roi_min, roi_max) -> Gaussians:
        return compact.decode(payload, n, params, roi_min, roi_max)


REGISTRY: dict[str, Codec] = {
    "f32": _FloatCodec("f32", np.dtype("<f4")),
    "f16": _FloatCodec("f16", np.dtype("<f2")),
    "compact": _CompactCodec(),
}
assert tuple(REGISTRY) == CODECS, "protocol.names.CODECS names the registry's codecs, in its order"


def codec_of(name: str) -> Codec:
    """The registered codec of this name."""
    codec = REGISTRY.get(name) if isinstance(name, str) else None
    if codec is None:
        raise ProtocolError(reason="codec", message=f"codec {name!r} is not one of {CODECS}")
    return codec


def resolve(codec: str | CodecSpec, options: dict) -> tuple[Codec, dict]:
    """(codec, validated options) of a codec name with its options, or of a spec (then no options besides)."""
    if isinstance(codec, CodecSpec):
        if options:
            raise ProtocolError(reason="option", message=f"a codec spec carries its options, got {sorted(options)}")
        c = codec_of(codec.name)
        return c, c.options(dict(codec.options))
    c = codec_of(codec)
    return c, c.options(options)


def bytes_per_gaussian(codec: str | CodecSpec, **options) -> int:
    """Payload bytes per Gaussian before entropy coding (f32: 96, f16: 48, compact: 18 by default)."""
    c, opts = resolve(codec, options)
    return c.bytes_per_gaussian(opts)


def decode_payload(
    buf, *, offset: int, length: int, n: int, codec: str, params, roi_min, roi_max
) -> Gaussians:
    """Decode n Gaussians from buf[offset : offset + length]; ``n`` is already bounded."""
    return codec_of(codec).decode(memoryview(buf)[offset : offset + length], n, params, roi_min, roi_max)
