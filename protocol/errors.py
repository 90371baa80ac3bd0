"""The one error type that leaves the protocol for bad bytes or bad message fields."""

from __future__ import annotations

from vogs_cp.errors import VogsCpError


class ProtocolError(VogsCpError):
    """A message that cannot be encoded, decoded, validated or verified.

    ``reason`` is a short machine-readable slug (``bad_magic``, ``truncated``, ``nonfinite``,
    ``signature``, ``replay``, ``stale``, ...) that counters and logs group by; the message
    names the field and what is wrong with it.
    """

    def __init__(self, message: str, *, reason: str) -> None:
        super().__init__(f"{message} [{reason}]")
        self.reason = reason
        self.detail = message
