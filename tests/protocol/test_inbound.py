"""The bounded inbound queue: caps per kind and sender and per kind, refusals counted by reason, a refused
message never built (copied), and what a frame of the run can need always fits."""

from __future__ import annotations

import queue
import threading

import pytest

from vogs_cp.protocol import MAX_MESSAGE_BYTES, keys
from vogs_cp.protocol.inbound import (
    MAX_CONTROL_BYTES,
    MESSAGE_OVERHEAD_BYTES,
    InboundQueue,
    Refused,
    inbound_limits,
    max_message_bytes,
    sender_of,
)


def _never():
    raise AssertionError("a refused message must not be built")


def test_a_message_longer_than_its_kind_allows_is_refused_unbuilt():
    q = InboundQueue(inbound_limits(agents=3), name="test")
    assert q.offer("tx", "641", MAX_MESSAGE_BYTES + 1, _never) == "too_large"
    assert q.offer("beacon", "641", MAX_CONTROL_BYTES + 1, _never) == "too_large"
    assert q.offer("clock", "", 1 << 20, lambda: "tick") is None  # a control message's header may be 1 MiB
    assert q.offer("nonsense", "641", 1, _never) == "too_large"  # a kind no process reads: nothing fits
    assert q.take_refused() == {"tx/too_large": 1, "beacon/too_large": 1, "nonsense/too_large": 1}
    assert q.take_refused() == {}  # handed on once
    assert q.refused == {"tx/too_large": 1, "beacon/too_large": 1, "nonsense/too_large": 1}
    assert q.get(timeout=0) == "tick"


def test_one_senders_flood_fills_its_own_class_only_and_taking_frees_it():
    limits = inbound_limits(agents=3)
    assert limits["tx"].bytes == 2 * (MAX_MESSAGE_BYTES + MESSAGE_OVERHEAD_BYTES)  # one packet per receiver
    q = InboundQueue(limits, name="test")
    big = 32_000_000
    accepted = [q.offer("tx", "rogue", big, lambda i=i: i) for i in range(10)]
    assert accepted.count(None) == 4  # one frame's packets at the largest size
    assert q.queued() == (4, 4 * (big + MESSAGE_OVERHEAD_BYTES))
    assert q.offer("tx", "641", big, lambda: "honest") is None  # another sender's class is untouched
    assert q.offer("beacon", "rogue", 300, lambda: "beacon") is None  # and so are its other kinds
    assert q.take_refused() == {"tx/queue_full": 6}
    assert [q.get(timeout=0) for _ in range(6)] == [0, 1, 2, 3, "honest", "beacon"]
    assert q.queued() == (0, 0)
    assert q.offer("tx", "rogue", big, lambda: "again") is None  # the class emptied as the worker took them
    assert q.get(timeout=0) == "again"
    with pytest.raises(queue.Empty):
        q.get(timeout=0)


def test_small_messages_count_their_overhead_and_a_kind_caps_every_sender_together():
    limits = inbound_limits(agents=2)
    q = InboundQueue(limits, name="test")
    results = [q.offer("stats", "641", 0, lambda: None) for _ in range(limits["stats"].messages + 10)]
    assert results.count(None) == limits["stats"].messages == 3 * (MAX_CONTROL_BYTES + MESSAGE_OVERHEAD_BYTES) // MESSAGE_OVERHEAD_BYTES
    assert q.take_refused() == {"stats/queue_full": 10}
    # the kind's cap: agents + launcher + broker classes full, then any sender is refused
    q = InboundQueue(limits, name="test")
    for sender in range(10):
        for _ in range(limits["clock"].messages):
            q.offer("clock", str(sender), 0, lambda: None)
    assert q.queued()[0] == (2 + 2) * limits["clock"].messages
    assert q.offer("clock", "641", 0, _never) == "queue_full"
    q = InboundQueue(limits, name="test")
    assert sum(q.offer("alive", "641", 0, lambda: None) is None for _ in range(3000)) == 2048


def test_a_refusal_by_the_one_who_builds_is_counted_and_frees_its_room():
    q = InboundQueue(inbound_limits(agents=3), name="test")

    def far_ahead():
        raise Refused("out_of_window")

    for _ in range(1000):
        assert q.offer("tx", "rogue", 32_000_000, far_ahead) == "out_of_window"
    assert q.queued() == (0, 0) and q.take_refused() == {"tx/out_of_window": 1000}
    with pytest.raises(ZeroDivisionError):
        q.offer("tx", "rogue", 10, lambda: 1 / 0)
    assert q.queued() == (0, 0)


def test_what_a_frame_can_need_fits():
    """One frame of every kind from every identity of a 7-agent run, each message at its largest, is admitted,
    and a window's worth of small messages too."""
    limits = inbound_limits(agents=7)
    q = InboundQueue(limits, name="test")
    for kind in ("tx", "rx", "beacon", "stats", "flush", "clock"):
        for sender in [str(i) for i in range(7)] + ["launcher", "broker"]:
            for _ in range({"tx": 6, "stats": 3}.get(kind, 1)):
                assert q.offer(kind, sender, max_message_bytes(kind), lambda: None) is None, kind
    assert q.take_refused() == {}
    q = InboundQueue(limits, name="test")
    for kind in ("tx", "rx", "beacon", "stats", "flush", "clock"):
        for _ in range(51 * {"tx": 6, "stats": 3}.get(kind, 1)):  # the broker's real-time window, 1 kB each
            assert q.offer(kind, "641", 1000, lambda: None) is None, kind
    assert q.take_refused() == {}


def test_offers_from_many_threads_keep_the_counts_exact():
    q = InboundQueue(inbound_limits(agents=3), name="test")
    cap = q.limits["stats"].messages

    def flood(sender: str) -> None:
        for _ in range(8000):
            q.offer("stats", sender, 0, lambda: None)

    threads = [threading.Thread(target=flood, args=(s,)) for s in ("1", "2", "3", "1", "2")]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert q.queued() == (3 * cap, 3 * cap * MESSAGE_OVERHEAD_BYTES)
    assert q.refused == {"stats/queue_full": 5 * 8000 - 3 * cap}


def test_a_keys_sender_names_its_class():
    run = "r1"
    assert sender_of("tx", keys.parse("tx", keys.key("tx", run=run, src="641", dst="650"))) == "641"
    assert sender_of("rx", keys.parse("rx", keys.key("rx", run=run, dst="650", src="641"))) == "641"
    assert sender_of("stats", keys.parse("stats", keys.key("stats", run=run, agent="broker"))) == "broker"
    assert sender_of("flush", keys.parse("flush", keys.key("flush", run=run, dst="650"))) == "650"
    assert sender_of("clock", keys.parse("clock", keys.key("clock", run=run))) == ""
