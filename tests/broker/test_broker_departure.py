"""A departure overtaken by the leaver's last messages: the broker's worker, in-process, without Zenoh.

Zenoh orders data among itself but not against liveliness declarations, so on a loaded router the
token of a sender that exits after its last packet can vanish before that packet reaches the broker.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch
from recording_broker import RecordingBroker

from vogs_cp import protocol
from vogs_cp.broker import process
from vogs_cp.broker.process import BrokerConfig
from vogs_cp.protocol import keys
from vogs_cp_core import Gaussians

RUN, SENDER, EGO = "r1", "641", "650"
ROI_MIN, ROI_MAX = (-20.0, -20.0, -2.3), (20.0, 20.0, 0.9)


class _Recorder(RecordingBroker):
    def __init__(self) -> None:
        super().__init__(BrokerConfig(RUN))

    def flushes(self) -> list[protocol.Flush]:
        return [protocol.decode(data) for key, data in self.published if key.startswith(f"vogs/{RUN}/flush/")]


def _packet(frame: int) -> bytes:
    n = 4
    rotations = torch.zeros(n, 4)
    rotations[:, 0] = 1.0
    gaussians = Gaussians(means=torch.zeros(n, 3), scales=torch.full((n, 3), 0.5), rotations=rotations,
                          opacities=torch.full((n,), 0.5), semantics=torch.full((n, 13), 1.0 / 13))
    message = protocol.GaussianPacket(SENDER, EGO, frame, frame, frame * 100_000_000, np.eye(4), ROI_MIN, ROI_MAX,
                                      gaussians)
    return protocol.encode(message)


def _alive(broker: _Recorder, agent: str, joined: bool) -> None:
    broker.feed("alive", keys.key("alive", run=RUN, agent=agent), joined=joined)


def _sender_frame(broker: _Recorder, frame: int) -> None:
    broker.feed("tx", keys.key("tx", run=RUN, src=SENDER, dst=EGO), _packet(frame))
    broker.feed("stats", keys.key("stats", run=RUN, agent=SENDER),
                protocol.encode(protocol.Stats(SENDER, frame, "sender", {})))


def _ego_frame(broker: _Recorder, frame: int) -> None:
    """The ego's beacon, and its sender Stats (it sends nothing itself)."""
    beacon = protocol.PoseBeacon(EGO, frame, frame * 100_000_000, np.eye(4), ROI_MIN, ROI_MAX, {})
    broker.feed("beacon", keys.key("beacon", run=RUN, agent=EGO), protocol.encode(beacon))
    broker.feed("stats", keys.key("stats", run=RUN, agent=EGO), protocol.encode(protocol.Stats(EGO, frame, "sender", {})))


@pytest.fixture
def broker(monkeypatch) -> _Recorder:
    monkeypatch.setattr(process, "LEAVE_GRACE_S", 0.2)
    recorder = _Recorder()
    _alive(recorder, SENDER, True)
    _alive(recorder, EGO, True)
    return recorder


def test_a_departure_overtaken_by_the_last_packet_keeps_the_packet(broker):
    _ego_frame(broker, 0)
    _sender_frame(broker, 0)
    _ego_frame(broker, 1)
    _alive(broker, SENDER, False)  # the token goes first ...
    _sender_frame(broker, 1)  # ... then the last packet and its Stats land
    assert [(f.frame, [o.sender for o in f.outcomes]) for f in broker.flushes()] == [(0, [SENDER]), (1, [SENDER])]
    assert broker.scheduler.packets_after_flush == 0


def test_a_departure_takes_effect_after_the_grace(broker):
    _ego_frame(broker, 0)
    _sender_frame(broker, 0)
    _ego_frame(broker, 1)
    _alive(broker, SENDER, False)  # gone for good: frame 1 waits for it only as long as the grace
    assert [f.frame for f in broker.flushes()] == [0]
    time.sleep(0.25)
    broker._run_due_timers()
    assert [(f.frame, f.outcomes) for f in broker.flushes()] == [(0, broker.flushes()[0].outcomes), (1, ())]
    assert SENDER in broker.scheduler.left


def test_a_token_back_within_the_grace_cancels_the_departure(broker):
    _alive(broker, SENDER, False)
    _alive(broker, SENDER, True)
    time.sleep(0.25)
    broker._run_due_timers()
    assert SENDER in broker.scheduler.alive and SENDER not in broker.scheduler.left


def test_the_brokers_own_token_is_no_agent_it_waits_for(broker):
    """The broker holds ``alive/broker`` once it is subscribed (the launcher waits for it) and its own watch of
    the tokens sees it: it must hold up no frame, and its going at the end is no departure."""
    _alive(broker, protocol.BROKER_ID, True)
    assert protocol.BROKER_ID not in broker.scheduler.alive
    _ego_frame(broker, 0)
    _sender_frame(broker, 0)
    assert [f.frame for f in broker.flushes()] == [0]
    _alive(broker, protocol.BROKER_ID, False)
    time.sleep(0.25)
    broker._run_due_timers()
    assert protocol.BROKER_ID not in broker.scheduler.left and broker.counters["rejected"] == 0
