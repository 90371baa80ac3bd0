"""The vehicle's inbox: nothing unverified is kept or displaces what is, far frames are refused, and every
refusal is counted by kind and reason."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from vogs_cp import protocol
from vogs_cp.agents.runtime.inbox import Inbox
from vogs_cp.agents.runtime.session import REFUSED, Event
from vogs_cp.protocol import keys
from vogs_cp.protocol.envelope import seal_delivery
from vogs_cp_core import Gaussians

RUN = "r1"
ROI = ((-10.0, -10.0, -3.0), (10.0, 10.0, 1.0))


BROKER = protocol.Signer(protocol.BROKER_ID, protocol.generate_keypair()[0])  # seals what rx() delivers


@pytest.fixture()
def ids():
    signers = {i: protocol.Signer(i, protocol.generate_keypair()[0]) for i in ("493", "941", protocol.LAUNCHER_ID)}
    signers[protocol.BROKER_ID] = BROKER
    return signers, protocol.KeyRegistry({i: s.public_key for i, s in signers.items()})


def gaussians(n: int = 4) -> Gaussians:
    sem = torch.zeros(n, 13)
    sem[:, 4] = 1.0
    return Gaussians(torch.zeros(n, 3), torch.full((n, 3), 0.3), torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
                     torch.full((n,), 0.5), sem)


def rx(data: bytes, *, src: str = "941", dst: str = "493", sealed: bool = True) -> Event:
    """``data`` on rx as the broker delivers it: sealed by the broker when it is a signed packet and ``sealed``."""
    try:
        seal = seal_delivery(data, signer=BROKER).hex() if sealed else None
    except protocol.ProtocolError:  # not a signed packet: the broker would not have delivered it, nothing to seal
        seal = None
    attachment = json.dumps({"latency_ms": 0.0, **({"seal": seal} if seal else {})}).encode()
    return Event("rx", keys.key("rx", run=RUN, dst=dst, src=src), data, 0, attachment=attachment)


def control(kind: str, data: bytes, **fields: str) -> Event:
    return Event(kind, keys.key(kind, run=RUN, **fields), data, 0)


def packet(frame: int = 0, seq: int = 0, n: int = 4) -> protocol.GaussianPacket:
    return protocol.GaussianPacket("941", "493", frame, seq, frame * 100_000_000, np.eye(4), *ROI, gaussians(n))


def inbox(registry) -> Inbox:
    return Inbox(latency_ms=lambda frame, t: None, me="493", verifier=protocol.Verifier(registry))


@pytest.mark.parametrize("copy_first", [True, False])
def test_a_packet_on_rx_without_the_brokers_seal_is_refused_and_never_displaces_the_delivered_one(ids, copy_first):
    """A client that copies a genuine packet from tx onto rx ahead of the channel model (an insider behind a router
    without the run's access control): it has no seal of the broker's, so it is refused (``unsealed``) before its
    signature or replay state is looked at, and the broker's delivery of the same packet is taken when it comes.
    A seal of another packet does not fit (``seal``)."""
    signers, registry = ids
    box = inbox(registry)
    real = protocol.encode(packet(n=4), signer=signers["941"])
    other = protocol.encode(packet(seq=1, n=2), signer=signers["941"])
    copies = [rx(real, sealed=False), Event("rx", rx(real).key, real, 0, attachment=rx(other).attachment)]
    for event in (copies + [rx(real)] if copy_first else [rx(real)] + copies):
        try:
            box.add(event)
        except protocol.ProtocolError:
            pass
    (kept,) = box.packets(0)
    assert (kept.sender, kept.seq, len(kept.message.gaussians)) == ("941", 0, 4)
    assert box.dropped == {"rx/unsealed": 1, "rx/seal": 1}
    assert box.rejected.get(0, {}) == {}
    unsigned = Inbox(latency_ms=lambda frame, t: None, me="493")  # --no-sign: no keys, nothing sealed or checked
    unsigned.add(rx(protocol.encode(packet(n=4)), sealed=False))
    assert len(unsigned.packets(0)) == 1


@pytest.mark.parametrize("forgery_first", [True, False])
def test_a_copy_signed_with_another_key_never_displaces_the_real_packet(ids, forgery_first):
    signers, registry = ids
    box = inbox(registry)
    real = protocol.encode(packet(n=4), signer=signers["941"])
    forged = protocol.encode(packet(n=2), signer=protocol.Signer("941", protocol.generate_keypair()[0]))
    for data in ([forged, real] if forgery_first else [real, forged]):
        box.add(rx(data))
    (kept,) = box.packets(0)
    assert (kept.sender, kept.seq, len(kept.message.gaussians), kept.n_bytes) == ("941", 0, 4, len(real))
    assert box.rejected.get(0, {}) == {}  # the claim the forgery made is gone once the real one passed
    assert box.dropped == {"rx/signature": 1}


def test_a_packet_whose_every_copy_fails_is_remembered_as_rejected(ids):
    signers, registry = ids
    box = inbox(registry)
    box.add(rx(protocol.encode(packet(seq=5), signer=protocol.Signer("941", protocol.generate_keypair()[0]))))
    assert box.packets(0) == [] and box.rejected[0] == {("941", 5): "signature"}
    box.add(rx(protocol.encode(protocol.GaussianPacket("941", "650", 0, 6, 0, np.eye(4), *ROI, gaussians()),
                               signer=signers["941"])))
    assert box.rejected[0][("941", 6)] == "wrong_receiver"


def test_frames_far_from_the_one_in_work_are_refused_and_memory_stays_bounded(ids):
    signers, registry = ids
    box = inbox(registry)
    box.current = 3
    for seq in range(200):
        box.add(rx(protocol.encode(packet(frame=999_999, seq=seq, n=64), signer=signers["941"])))
    box.add(control("beacon", protocol.encode(protocol.PoseBeacon("941", 999_999, 0, np.eye(4), *ROI),
                                              signer=signers["941"]), agent="941"))
    box.add(rx(protocol.encode(packet(frame=4, seq=500), signer=signers["941"])))
    assert box.arrived.keys() == {4} and box.beacons == {} and box.rejected == {}
    assert box.dropped == {"rx/out_of_window": 200, "beacon/out_of_window": 1}


def test_control_messages_are_checked_by_role(ids):
    signers, registry = ids
    box = inbox(registry)
    tick = protocol.Clock(1, 100_000_000)
    flush = protocol.Flush("493", 0, 0, ())
    box.add(control("clock", protocol.encode(tick, signer=signers["941"])))  # an agent posing as the launcher
    box.add(control("clock", protocol.encode(tick)))  # unsigned
    box.add(control("flush", protocol.encode(flush, signer=signers["941"]), dst="493"))
    box.add(control("stats", protocol.encode(protocol.Stats("941", 0, "sender", {"skipped": 1.0})), agent="941"))
    assert box.ticks == set() and box.flushes == {} and box.skipped == {}
    assert box.dropped == {"clock/wrong_role": 1, "clock/unsigned": 1, "flush/wrong_role": 1, "stats/unsigned": 1}
    box.add(control("clock", protocol.encode(tick, signer=signers[protocol.LAUNCHER_ID])))
    box.add(control("flush", protocol.encode(flush, signer=signers[protocol.BROKER_ID]), dst="493"))
    assert box.ticks == {1} and box.flushes == {0: flush}


def test_departure_and_return_follow_the_liveliness_token():
    box = Inbox(latency_ms=lambda frame, t: None, me="493")
    key = keys.key("alive", run=RUN, agent="941")
    box.add(Event("alive", key, b"", 0, joined=False))
    assert box.departed == {"941"}
    box.add(Event("alive", key, b"", 0, joined=True))
    assert box.departed == set()


def test_the_runs_own_messages_behind_the_window_are_late_control_not_dropped(ids):
    """A flush, beacon, Stats or packet of a frame the vehicle has left behind (real-time clock) is counted in
    ``late_control``, never among the forged or malformed; a forgery that late is still a forgery."""
    signers, registry = ids
    box = inbox(registry)
    box.current = 10
    box.add(control("flush", protocol.encode(protocol.Flush("493", 3, 0, ()), signer=signers[protocol.BROKER_ID]),
                    dst="493"))
    box.add(control("beacon", protocol.encode(protocol.PoseBeacon("941", 2, 0, np.eye(4), *ROI),
                                              signer=signers["941"]), agent="941"))
    box.add(control("stats", protocol.encode(protocol.Stats("941", 1, "sender", {}), signer=signers["941"]),
                    agent="941"))
    box.add(rx(protocol.encode(packet(frame=4, seq=4), signer=signers["941"])))
    forged = protocol.Signer("941", protocol.generate_keypair()[0])
    box.add(rx(protocol.encode(packet(frame=5, seq=5), signer=forged)))
    assert box.late_control == {"flush": 1, "beacon": 1, "stats": 1, "rx": 1}
    assert box.dropped == {"rx/signature": 1}
    assert box.flushes == {} and box.beacons == {} and box.arrived == {}


def test_the_launchers_start_gives_frame_zeros_wall_time(ids):
    signers, registry = ids
    box = inbox(registry)
    start = protocol.Stats(protocol.LAUNCHER_ID, 0, "start", {"t0_wall_ns": float(1_700_000_000_000_000_000)})
    box.add(control("stats", protocol.encode(start), agent=protocol.LAUNCHER_ID))
    assert box.start_wall_ns is None and box.dropped == {"stats/unsigned": 1}  # only the launcher's signed one counts
    box.add(control("stats", protocol.encode(start, signer=signers[protocol.LAUNCHER_ID]), agent=protocol.LAUNCHER_ID))
    assert box.start_wall_ns == int(float(1_700_000_000_000_000_000))


def test_a_flush_of_another_receiver_is_refused_and_the_first_flush_of_a_frame_stays(ids):
    """An insider republishes the broker's genuine flush of receiver 941 on ``flush/493``: refused by its receiver
    field. A second flush of a frame never replaces the first: signed, the verifier refuses it as a replay of the
    receiver's stream; unsigned (--no-sign), the inbox keeps the first (``flush/duplicate``)."""
    signers, registry = ids
    broker = signers[protocol.BROKER_ID]
    box = inbox(registry)
    theirs = protocol.Flush("941", 0, 5, (protocol.LinkOutcome("493", 0, 100, "delivered", "", 1.0),))
    box.add(control("flush", protocol.encode(theirs, signer=broker), dst="493"))
    assert box.flushes == {} and box.dropped == {"flush/wrong_receiver": 1}
    mine = protocol.Flush("493", 0, 7, (protocol.LinkOutcome("941", 0, 100, "lost", "loss"),))
    box.add(control("flush", protocol.encode(mine, signer=broker), dst="493"))
    assert box.flushes == {0: mine}
    # a second genuine flush of frame 0 (a replayed stream): refused, the first stays
    box.add(control("flush", protocol.encode(protocol.Flush("493", 0, 8, ()), signer=broker), dst="493"))
    assert box.flushes == {0: mine} and box.dropped == {"flush/wrong_receiver": 1, "flush/replay": 1}

    unsigned = Inbox(latency_ms=lambda frame, t: None, me="493")  # --no-sign: nothing is verified
    first, second = protocol.Flush("493", 1, 1, ()), protocol.Flush("493", 1, 2, mine.outcomes)
    for flush in (first, second):
        unsigned.add(control("flush", protocol.encode(flush), dst="493"))
    assert unsigned.flushes == {1: first} and unsigned.dropped == {"flush/duplicate": 1}


class CountingVerifier(protocol.Verifier):
    """Counts the signatures it checks."""

    checked = 0

    def verify(self, **kwargs) -> None:
        self.checked += 1
        super().verify(**kwargs)


def test_a_frame_too_far_ahead_is_refused_before_its_signature_is_checked(ids):
    """The cheap check first: a message of a frame past the window is refused on its unverified header, forged
    or not, without a signature check; one inside the window, or behind it, is verified."""
    signers, registry = ids
    verifier = CountingVerifier(registry)
    box = Inbox(latency_ms=lambda frame, t: None, me="493", verifier=verifier)
    box.current = 3
    stranger = protocol.Signer("941", protocol.generate_keypair()[0])
    far = 999_999
    box.add(rx(protocol.encode(packet(frame=far, seq=far), signer=stranger)))
    box.add(control("beacon", protocol.encode(protocol.PoseBeacon("941", far, 0, np.eye(4), *ROI), signer=stranger),
                    agent="941"))
    box.add(control("flush", protocol.encode(protocol.Flush("493", far, 0, ()), signer=signers[protocol.BROKER_ID]),
                    dst="493"))
    box.add(control("clock", protocol.encode(protocol.Clock(far, 0), signer=stranger)))
    box.add(control("stats", protocol.encode(protocol.Stats("941", far, "sender", {}), signer=stranger), agent="941"))
    assert verifier.checked == 0
    assert box.dropped == {f"{kind}/out_of_window": 1 for kind in ("rx", "beacon", "flush", "clock", "stats")}
    box.add(control("beacon", protocol.encode(protocol.PoseBeacon("941", 4, 0, np.eye(4), *ROI), signer=stranger),
                    agent="941"))
    box.add(control("beacon", protocol.encode(protocol.PoseBeacon("941", 0, 0, np.eye(4), *ROI), signer=stranger),
                    agent="941"))  # behind the window: verified first, a forgery
    assert verifier.checked == 2 and box.dropped["beacon/signature"] == 2
    # the genuine flush refused ahead was never verified, so its stream's replay state is untouched: it is
    # taken once its frame is in the window
    box.current = far
    box.add(control("flush", protocol.encode(protocol.Flush("493", far, 0, ()), signer=signers[protocol.BROKER_ID]),
                    dst="493"))
    assert far in box.flushes


def test_what_the_bus_refused_is_added_to_the_drops():
    box = Inbox(latency_ms=lambda frame, t: None, me="493")
    box.add(Event(REFUSED, "", b'{"rx/queue_full": 3, "beacon/too_large": 1}', 0))
    box.add(Event(REFUSED, "", b'{"rx/queue_full": 2}', 0))
    box.add(Event(REFUSED, "", b"{}", 0))
    assert box.dropped == {"rx/queue_full": 5, "beacon/too_large": 1}


def test_a_flooded_bus_refuses_beyond_its_caps_and_hands_the_counts_on(zenoh_shm_guard):
    """A real router and a Bus whose beacon class holds 3 messages of 100 kB: of 10 beacons of one sender put while
    nobody takes events, 3 are queued and 7 refused (``beacon/queue_full``), another sender's beacon is queued, a
    beacon longer than any can be is refused unread (``beacon/too_large``); one REFUSED event carries the counts."""
    import time

    import zenoh

    from vogs_cp.agents.runtime.session import Bus
    from vogs_cp.broker.zenoh_config import free_port, loopback_endpoint, make_config
    from vogs_cp.protocol.inbound import MAX_CONTROL_BYTES, MESSAGE_OVERHEAD_BYTES, Limit, inbound_limits

    endpoint = loopback_endpoint(free_port())
    beacon = 100_000
    limits = {**inbound_limits(agents=2), "beacon": Limit(3 * (beacon + MESSAGE_OVERHEAD_BYTES), 1 << 30,
                                                          MAX_CONTROL_BYTES)}
    with zenoh.open(make_config(mode="router", listen=[endpoint])) as router, \
            Bus(make_config(mode="client", connect=[endpoint]), run=RUN, limits=limits) as bus:
        bus.subscribe("beacon")
        deadline = time.monotonic() + 20.0  # until the router has heard of the subscription
        while (probe := bus.next_event(0.1)) is None and time.monotonic() < deadline:
            router.put(keys.key("beacon", run=RUN, agent="-2"), b"probe")
        assert probe is not None and probe.payload == b"probe"
        while bus.next_event(0.3) is not None:  # the probes still on their way
            pass
        for i in range(10):
            router.put(keys.key("beacon", run=RUN, agent="941"), bytes([i]) * beacon)
        router.put(keys.key("beacon", run=RUN, agent="-1"), b"another sender")
        router.put(keys.key("beacon", run=RUN, agent="941"), bytes(MAX_CONTROL_BYTES + 1))
        events, deadline = [], time.monotonic() + 10.0
        while time.monotonic() < deadline and sum(e.kind == "beacon" for e in events) < 4:
            if (event := bus.next_event(0.1)) is not None:
                events.append(event)
        while (event := bus.next_event(0.5)) is not None:
            events.append(event)
    beacons = [e.payload for e in events if e.kind == "beacon"]
    assert beacons == [bytes([0]) * beacon, bytes([1]) * beacon, bytes([2]) * beacon, b"another sender"]
    box = Inbox(latency_ms=lambda frame, t: None, me="493")
    for event in events:
        if event.kind == REFUSED:
            box.add(event)
    assert box.dropped == {"beacon/queue_full": 7, "beacon/too_large": 1} == bus.dropped
    assert sum(e.kind == REFUSED for e in events) <= 2


def test_a_rejoining_agent_takes_its_lower_bound_only_from_a_fresh_ticked_word_of_the_launcher(ids):
    """The launcher says after each tick which frame it ticked and when (TICKED_ROLE): a fresh process takes no
    tick below the newest such frame, so an old genuine tick replayed to it cannot set it back. An old word (its
    wall time past TICKED_FRESH_S) is no bound; an unsigned one or one signed with another key is refused."""
    import time

    from vogs_cp.lifeline import TICKED_FRESH_S, TICKED_ROLE

    signers, registry = ids
    box = inbox(registry)

    def ticked(frame: int, age_s: float) -> Event:
        word = protocol.Stats(protocol.LAUNCHER_ID, frame, TICKED_ROLE, {"t_wall_ns": float(time.time_ns() - age_s * 1e9)})
        return control("stats", protocol.encode(word, signer=signers[protocol.LAUNCHER_ID]), agent=protocol.LAUNCHER_ID)

    box.add(ticked(3, age_s=TICKED_FRESH_S + 20))  # replayed from long ago
    assert box.ticked is None
    box.add(ticked(12, age_s=0.1))
    box.add(ticked(11, age_s=0.0))  # an older frame's word, late: the bound stays
    assert box.ticked == 12
    forged = protocol.Stats(protocol.LAUNCHER_ID, 40, TICKED_ROLE, {"t_wall_ns": float(time.time_ns())})
    stranger = protocol.Signer(protocol.LAUNCHER_ID, protocol.generate_keypair()[0])  # not the run's launcher key
    box.add(control("stats", protocol.encode(forged, signer=stranger), agent=protocol.LAUNCHER_ID))
    box.add(control("stats", protocol.encode(forged), agent=protocol.LAUNCHER_ID))  # unsigned
    assert box.ticked == 12 and box.dropped == {"stats/signature": 1, "stats/unsigned": 1}
