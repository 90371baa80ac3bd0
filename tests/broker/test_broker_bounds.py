"""The broker's bounds, in-process without Zenoh: its inbound queue is capped per kind and sender and counts
what it refuses among the broker's drops, and a frame past its window is refused on the unverified header,
before any signature is checked (issue 33: a flood of far-future 32 MB packets waited for signature checks in
an unbounded queue and took the broker from 65 to 2,340 MB)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
import torch
from recording_broker import RecordingBroker

from vogs_cp import protocol
from vogs_cp.broker.process import BrokerConfig
from vogs_cp.protocol import inbound, keys
from vogs_cp_core import Gaussians

RUN, SENDER, EGO = "r1", "641", "650"
ROI_MIN, ROI_MAX = (-20.0, -20.0, -2.3), (20.0, 20.0, 0.9)


class _Recorder(RecordingBroker):
    """The recording broker with its verifier counting the signatures it checks."""

    def __init__(self, registry) -> None:
        super().__init__(BrokerConfig(RUN, registry=registry))
        self.checked = 0
        verify = self.verifier.verify

        def counting(**kwargs):
            self.checked += 1
            return verify(**kwargs)

        self.verifier.verify = counting

    def broker_stats(self) -> list[protocol.Stats]:
        return [protocol.decode(data) for key, data in self.published if key == keys.key("stats", run=RUN,
                                                                                          agent=protocol.BROKER_ID)]


@dataclass
class _Payload:
    data: bytes
    copied: int = 0

    def __len__(self) -> int:
        return len(self.data)

    def to_bytes(self) -> bytes:
        self.copied += 1
        return self.data


@dataclass
class _Sample:
    """What the broker's Zenoh callback reads of a sample."""

    key_expr: str
    payload: _Payload


@pytest.fixture
def signers():
    return {i: protocol.Signer(i, protocol.generate_keypair()[0]) for i in (SENDER, EGO, protocol.BROKER_ID,
                                                                              protocol.LAUNCHER_ID)}


@pytest.fixture
def broker(tmp_path, signers) -> _Recorder:
    path = tmp_path / "registry.json"
    path.write_text(protocol.KeyRegistry({i: s.public_key for i, s in signers.items()}).to_json())
    recorder = _Recorder(path)
    for agent in (SENDER, EGO):
        recorder.feed("alive", keys.key("alive", run=RUN, agent=agent))
    return recorder


def _packet(frame: int, signer: protocol.Signer, n: int = 4) -> bytes:
    rotations = torch.zeros(n, 4)
    rotations[:, 0] = 1.0
    gaussians = Gaussians(means=torch.zeros(n, 3), scales=torch.full((n, 3), 0.5), rotations=rotations,
                          opacities=torch.full((n,), 0.5), semantics=torch.full((n, 13), 1.0 / 13))
    message = protocol.GaussianPacket(SENDER, EGO, frame, frame, frame * 100_000_000, np.eye(4), ROI_MIN, ROI_MAX,
                                      gaussians)
    return protocol.encode(message, signer=signer)


TX = keys.key("tx", run=RUN, src=SENDER, dst=EGO)


def test_a_frame_past_the_window_is_refused_before_its_signature_is_checked(broker, signers):
    stranger = protocol.Signer(SENDER, protocol.generate_keypair()[0])
    far = 999_999
    broker.feed("tx", TX, _packet(far, stranger))
    broker.feed("tx", TX, _packet(far, signers[SENDER]))  # genuine, but still past the window
    beacon = protocol.PoseBeacon(SENDER, far, 0, np.eye(4), ROI_MIN, ROI_MAX, {})
    broker.feed("beacon", keys.key("beacon", run=RUN, agent=SENDER), protocol.encode(beacon, signer=stranger))
    stats = protocol.Stats(SENDER, far, "sender", {})
    broker.feed("stats", keys.key("stats", run=RUN, agent=SENDER), protocol.encode(stats, signer=stranger))
    assert broker.checked == 0
    assert broker.dropped == {"tx/out_of_window": 2, "beacon/out_of_window": 1, "stats/out_of_window": 1}
    broker.feed("tx", TX, _packet(0, stranger))  # in the window: verified, a forgery
    assert broker.checked == 1 and broker.dropped["tx/signature"] == 1
    # the real frame 0 goes through as ever
    broker.feed("tx", TX, _packet(0, signers[SENDER]))
    for agent in (SENDER, EGO):
        beacon = protocol.PoseBeacon(agent, 0, 0, np.eye(4), ROI_MIN, ROI_MAX, {})
        broker.feed("beacon", keys.key("beacon", run=RUN, agent=agent), protocol.encode(beacon, signer=signers[agent]))
    for agent in (SENDER, EGO):
        done = protocol.Stats(agent, 0, "sender", {})
        broker.feed("stats", keys.key("stats", run=RUN, agent=agent), protocol.encode(done, signer=signers[agent]))
    assert broker.counters["packets_forwarded"] == 1
    (stats,) = broker.broker_stats()
    assert stats.counters["dropped/tx/out_of_window"] == 2 and stats.counters["dropped/tx/signature"] == 1


def test_the_callback_queues_within_the_caps_and_the_refusals_reach_the_brokers_stats(broker, signers):
    """Nothing takes from the queue here (no worker): one sender's tx class fills at one frame of packets of the
    largest size, a longer message is refused before it is copied, and both counts are in the broker's Stats."""
    overhead = inbound.MESSAGE_OVERHEAD_BYTES
    assert broker._inbox.limits["tx"].bytes == protocol.MAX_MESSAGE_BYTES + overhead  # 2 agents: 1 receiver
    big = _Payload(bytes(40_000_000))
    huge = _Payload(bytes(protocol.MAX_MESSAGE_BYTES + 1))
    for _ in range(3):
        broker._on_sample(_Sample(TX, big))
    broker._on_sample(_Sample(TX, huge))
    assert (big.copied, huge.copied) == (1, 0)  # one fits 64 MiB; the rest never copied
    other = _Payload(b"x" * 100)
    broker._on_sample(_Sample(keys.key("beacon", run=RUN, agent=EGO), other))
    assert other.copied == 1  # another kind and sender: untouched by the flood
    broker._count_refused()
    assert broker.dropped == {"tx/queue_full": 2, "tx/too_large": 1}
    assert broker._inbox.queued() == (2, 40_000_100 + 2 * overhead)
    # a frame closes: the broker's Stats carry the queue's refusals
    for agent in (SENDER, EGO):
        done = protocol.Stats(agent, 0, "sender", {})
        broker.feed("stats", keys.key("stats", run=RUN, agent=agent), protocol.encode(done, signer=signers[agent]))
    (stats,) = broker.broker_stats()
    assert stats.counters["dropped/tx/queue_full"] == 2 and stats.counters["dropped/tx/too_large"] == 1
