"""The broker's frame logic without Zenoh: canonical order, lockstep flushes, liveliness, real-time due times."""

from __future__ import annotations

import pytest

from vogs_cp.broker.channel import PRESETS, ChannelConfig, ChannelModel, LinkParams
from vogs_cp.broker.schedule import Delivery, FrameFlush, FrameScheduler, TxPacket
from vogs_cp.broker.settings import add_setting_arguments, channel_config_from_args

MS = 1_000_000


def _scheduler(clock: str = "virtual", **link: object) -> FrameScheduler:
    return FrameScheduler(ChannelModel(ChannelConfig("t", LinkParams(**link))), clock=clock)


def _packet(
    sender: str, receiver: str, *, seq: int, frame: int = 0, n_bytes: int = 1000, t_ns: int = 0
) -> TxPacket:
    return TxPacket(sender, receiver, frame, seq, t_ns, bytes([seq % 256]) * n_bytes)


def test_virtual_frame_waits_for_every_alive_sender_then_uses_canonical_order():
    sched = _scheduler(rate_bps=8e6)  # 1000 bytes = 1 ms
    for agent in ("1", "2", "ego"):
        sched.join(agent)
    sched.beacon("ego", frame=0, xy=(0.0, 0.0), t_capture_ns=0)
    # arrival order: 2's packets, then 1's; both to ego, on separate links
    assert sched.packet(_packet("2", "ego", seq=1), now_ns=5) == []
    assert sched.packet(_packet("2", "ego", seq=0), now_ns=6) == []
    assert sched.packet(_packet("1", "ego", seq=0), now_ns=7) == []
    assert sched.sender_done("2", frame=0, now_ns=8) == []
    assert sched.sender_done("1", frame=0, now_ns=9) == []
    actions = sched.sender_done("ego", frame=0, now_ns=10)
    deliveries = [a for a in actions if isinstance(a, Delivery)]
    assert all(a.due_ns is None for a in actions)
    assert isinstance(actions[-1], FrameFlush) and actions.index(actions[-1]) == len(deliveries)
    # link 2->ego: seq 0 goes first (canonical), seq 1 queues behind it
    times = {(d.packet.sender, d.packet.seq): d.t_delivery_ns for d in deliveries}
    assert times == {("1", 0): 1 * MS, ("2", 0): 1 * MS, ("2", 1): 2 * MS}
    assert [(d.packet.sender, d.packet.seq) for d in deliveries] == [("1", 0), ("2", 0), ("2", 1)]
    flush = actions[-1]
    assert list(flush.outcomes) == ["ego"]
    assert [(o.sender, o.seq, o.status, o.latency_ms) for o in flush.outcomes["ego"]] == [
        ("1", 0, "delivered", 1.0),
        ("2", 0, "delivered", 1.0),
        ("2", 1, "delivered", 2.0),
    ]
    assert flush.links[("2", "ego")].bytes_delivered == 2000
    assert flush.t_flush_ns == 2 * MS
    # a packet of a flushed frame is counted and dropped
    assert sched.packet(_packet("1", "ego", seq=9), now_ns=11) == [] and sched.packets_after_flush == 1


def test_virtual_fates_do_not_depend_on_arrival_order():
    def run(order: list[int]) -> list:
        sched = _scheduler(rate_bps=8e6, loss=0.3, jitter_ms=1.0)
        sched.join("a")
        packets = [_packet("a", r, seq=s) for r in ("x", "y") for s in range(5)]
        for i in order:
            sched.packet(packets[i], now_ns=i)
        flush = sched.sender_done("a", frame=0, now_ns=100)[-1]
        return sorted(flush.outcomes.items())

    assert run(list(range(10))) == run(list(reversed(range(10))))


def test_flush_for_every_beacon_agent_even_without_packets_and_leave_releases_a_frame():
    sched = _scheduler()
    for agent in ("a", "b", "ego"):
        sched.join(agent)
        sched.beacon(agent, frame=3, xy=(0.0, 0.0), t_capture_ns=300 * MS)
    assert sched.sender_done("a", frame=3, now_ns=0) == []
    assert sched.sender_done("ego", frame=3, now_ns=0) == []
    (flush,) = sched.leave("b", now_ns=0)  # b will never send its Stats: it no longer holds frame 3 up
    assert isinstance(flush, FrameFlush) and flush.frame == 3
    assert flush.outcomes == {"a": (), "b": (), "ego": ()}
    assert flush.t_flush_ns == 300 * MS


def test_realtime_packets_meet_the_model_on_arrival_and_flush_after_last_delivery():
    sched = _scheduler("realtime", rate_bps=8e6, latency_ms=10.0)
    sched.join("a")
    (d0,) = sched.packet(_packet("a", "ego", seq=0), now_ns=100 * MS)
    (d1,) = sched.packet(_packet("a", "ego", seq=1), now_ns=100 * MS + 500_000)
    assert d0.due_ns == d0.t_delivery_ns == 111 * MS  # 100 + 1 (wire) + 10
    assert d1.due_ns == 112 * MS  # queued behind d0 until 101 ms
    (flush,) = sched.sender_done("a", frame=0, now_ns=102 * MS)
    assert flush.due_ns == 112 * MS and flush.t_flush_ns == 112 * MS
    assert [o.latency_ms for o in flush.outcomes["ego"]] == [11.0, 11.5]


def test_realtime_lost_packet_is_only_in_the_flush():
    sched = _scheduler("realtime", loss=1.0)
    sched.join("a")
    assert sched.packet(_packet("a", "ego", seq=0), now_ns=5 * MS) == []
    (flush,) = sched.sender_done("a", frame=0, now_ns=6 * MS)
    assert flush.due_ns == 6 * MS
    (outcome,) = flush.outcomes["ego"]
    assert (outcome.status, outcome.reason, outcome.latency_ms) == ("lost", "loss", None)
    assert sched.totals[("a", "ego")].packets_lost["loss"] == 1


def test_channel_flags_build_the_preset_with_overrides():
    import argparse

    parser = argparse.ArgumentParser()
    add_setting_arguments(parser)
    config = channel_config_from_args(
        parser.parse_args(["--channel", "dsrc", "--latency", "7", "--shared-medium"])
    )
    assert config.link.latency_ms == 7.0 and config.link.rate_bps == 6e6 and config.shared_medium
    assert channel_config_from_args(parser.parse_args([])) == PRESETS["ideal"]
    assert channel_config_from_args(parser.parse_args(["--channel", "cv2x", "--rate", "6M"])).link.rate_bps == 6e6
    with pytest.raises(SystemExit):
        parser.parse_args(["--channel", "wifi"])


def test_frames_past_the_window_are_refused_so_nothing_buffers_without_bound():
    from vogs_cp.broker.schedule import OutOfWindow

    sched = FrameScheduler(ChannelModel(ChannelConfig("t", LinkParams())), clock="virtual", window=3)
    sched.join("1")
    for frame in (0, 1, 2, 3):  # the newest closed frame is -1: frames up to 2 are held
        if frame <= 2:
            assert sched.packet(_packet("1", "ego", seq=frame, frame=frame), now_ns=0) == []
        else:
            with pytest.raises(OutOfWindow, match="frame 3 is more than 3 frames past"):
                sched.packet(_packet("1", "ego", seq=frame, frame=frame), now_ns=0)
    with pytest.raises(OutOfWindow):
        sched.beacon("1", frame=999_999, xy=(0.0, 0.0), t_capture_ns=0)
    with pytest.raises(OutOfWindow):
        sched.sender_done("1", frame=999_999, now_ns=0)
    assert sched.sender_done("1", frame=0, now_ns=0)  # frame 0 closes: the window moves on
    assert sched.packet(_packet("1", "ego", seq=9, frame=3), now_ns=0) == []
    assert len(sched._frames) == 3  # frames 1, 2, 3: nothing of 999_999


def test_a_rejoining_agent_holds_up_only_the_frames_after_those_under_way():
    sched = _scheduler()
    for agent in ("a", "ego"):
        sched.join(agent)
    assert sched.sender_done("ego", frame=0, now_ns=0) == []
    assert sched.leave("a", now_ns=0)  # a is gone: frame 0 closes without it
    assert sched.sender_done("ego", frame=1, now_ns=0)
    assert sched.sender_done("ego", frame=2, now_ns=0)
    assert sched.sender_done("ego", frame=3, now_ns=0)
    sched.packet(_packet("ego", "x", seq=1, frame=4), now_ns=0)  # frame 4 under way when a comes back
    sched.join("a")  # its token is back: it holds nothing up until it says where it starts
    (flush,) = sched.sender_done("ego", frame=4, now_ns=0)[-1:]
    assert flush.frame == 4
    assert sched.rejoin("a", frame=5, now_ns=0) == []
    assert sched.sender_done("ego", frame=5, now_ns=0) == []  # from frame 5 on it is waited for
    (flush,) = sched.sender_done("a", frame=5, now_ns=0)[-1:]
    assert flush.frame == 5
