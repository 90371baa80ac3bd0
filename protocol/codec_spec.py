"""A run's codec as one object: the codec's name and compact's precision preset, resolved once from the
flags. Imports nothing heavy (the run's flags are checked with it before torch loads); the codecs
themselves are in ``protocol.codecs``, whose ``REGISTRY`` holds one object per name."""

from __future__ import annotations

from dataclasses import dataclass, field
from types import MappingProxyType

from vogs_cp.protocol.errors import ProtocolError
from vogs_cp.protocol.names import CODECS, PRECISIONS


@dataclass(frozen=True)
class CodecSpec:
    """``name``: one of ``CODECS``; ``precision``: a preset of ``PRECISIONS`` (the one home of the presets'
    bit counts), which sets compact's options; ``options`` are the preset's, given to the codec."""

    name: str = "f32"
    precision: str = "full"
    options: MappingProxyType = field(init=False, compare=False, repr=False)

    def __post_init__(self) -> None:
        if self.name not in CODECS:
            raise ProtocolError(reason="codec", message=f"codec {self.name!r} is not one of {CODECS}")
        if self.precision not in PRECISIONS:
            raise ProtocolError(reason="option", message=f"precision {self.precision!r} is not one of "
                                                         f"{tuple(PRECISIONS)}")
        given = PRECISIONS[self.precision]
        if given and self.name != "compact":
            raise ProtocolError(reason="option", message=f"precision {self.precision} sets compact's bits; codec "
                                                         f"{self.name} has none")
        object.__setattr__(self, "options", MappingProxyType(dict(given)))

    def resolved(self) -> dict:
        """Every option the codec runs with, defaults filled in (loads the codec): what the records name."""
        from vogs_cp.protocol.codecs import codec_of

        return codec_of(self.name).options(dict(self.options))

    def record(self) -> dict:
        """The whole spec, for tx.jsonl, summary.json and sweep rows."""
        return {"name": self.name, "precision": self.precision, "options": self.resolved()}

    def label(self) -> str:
        return self.name if self.precision == "full" else f"{self.name} ({self.precision})"
