"""The broker's worker in-process, without Zenoh: what it would publish is recorded, what it would receive is fed
(the tests of tests/broker import it, as tests/scenarios imports numpy_yaml)."""

from __future__ import annotations

import time

from vogs_cp.broker.process import Broker, _Inbound


class RecordingBroker(Broker):
    """The broker with its publications recorded (``published``: key, bytes) instead of put on a session."""

    def __init__(self, config) -> None:
        super().__init__(config)
        self.published: list[tuple[str, bytes]] = []

    def _put(self, key: str, data: bytes, *, attachment: bytes | None = None) -> None:
        self.published.append((key, data))

    def feed(self, kind: str, key: str, payload: bytes = b"", *, joined: bool = True) -> None:
        """One message (or a token, ``kind`` "alive") as the worker takes it, then the timers that are due."""
        self._handle(_Inbound(kind, key, payload, time.time_ns(), joined))
        self._run_due_timers()
