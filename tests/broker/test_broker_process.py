"""A real `vogs-cp broker` subprocess and two client sessions on 127.0.0.1 exchange packets through it."""

from __future__ import annotations

import itertools
import json
import queue
import signal

import numpy as np
import pytest
import torch
import zenoh
from proc_helpers import vogs_cp_argv, wait_until

from vogs_cp import protocol
from vogs_cp.broker.channel import ChannelModel, preset
from vogs_cp.broker.zenoh_config import loopback_endpoint, make_config
from vogs_cp.protocol import keys
from vogs_cp_core import Gaussians

pytestmark = pytest.mark.integration

ROI_MIN, ROI_MAX = (-20.0, -20.0, -2.3), (20.0, 20.0, 0.9)
EVENT_TIMEOUT_S = 20.0


def _gaussians(n: int, *, seed: int) -> Gaussians:
    gen = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(ROI_MIN), torch.tensor(ROI_MAX)
    rotations = torch.zeros(n, 4)
    rotations[:, 0] = 1.0
    return Gaussians(
        means=lo + torch.rand(n, 3, generator=gen) * (hi - lo),  # [n, 3]
        scales=torch.full((n, 3), 0.5),
        rotations=rotations,  # [n, 4]
        opacities=torch.full((n,), 0.5),
        semantics=torch.full((n, 13), 1.0 / 13),
    )


def _pose(x: float, y: float) -> np.ndarray:
    pose = np.eye(4)
    pose[:2, 3] = (x, y)
    return pose  # [4, 4]


class _Client:
    """One agent's Zenoh client session: alive token, inbox of rx and flush samples. Every sample takes the
    next number of one counter as it arrives, so tests can tell in which order rx and flush samples came."""

    def __init__(self, endpoint: str, *, run: str, agent: str) -> None:
        self.run, self.agent = run, agent
        self.session = zenoh.open(make_config(mode="client", connect=[endpoint]))
        self.rx: queue.Queue = queue.Queue()  # (arrival number, key, payload, the broker's attachment)
        self.flush: queue.Queue = queue.Queue()  # (arrival number, payload)
        arrivals = itertools.count()
        self._subs = [
            self.session.declare_subscriber(
                keys.wildcard("rx", run=run, dst=agent),
                lambda s: self.rx.put((next(arrivals), str(s.key_expr), s.payload.to_bytes(),
                                       json.loads(s.attachment.to_bytes()) if s.attachment is not None else None)),
            ),
            self.session.declare_subscriber(
                keys.key("flush", run=run, dst=agent), lambda s: self.flush.put((next(arrivals), s.payload.to_bytes()))
            ),
        ]
        self.token = self.session.liveliness().declare_token(keys.key("alive", run=run, agent=agent))

    def put(self, name: str, message: object, **fields: str) -> None:
        self.session.put(
            keys.key(name, run=self.run, **fields),
            protocol.encode(message),
            congestion_control=zenoh.CongestionControl.BLOCK,
        )

    def beacon(self, *, frame: int, xy: tuple[float, float], allowance: dict[str, int] | None = None) -> None:
        message = protocol.PoseBeacon(
            self.agent, frame, frame * 100_000_000, _pose(*xy), ROI_MIN, ROI_MAX, allowance or {}
        )
        self.put("beacon", message, agent=self.agent)

    def packet(self, receiver: str, *, frame: int, seq: int, n_gaussians: int) -> bytes:
        """Encode and send one packet; returns its bytes."""
        message = protocol.GaussianPacket(
            self.agent,
            receiver,
            frame,
            seq,
            frame * 100_000_000,
            _pose(0.0, 0.0),
            ROI_MIN,
            ROI_MAX,
            _gaussians(n_gaussians, seed=seq),
        )
        data = protocol.encode(message)
        self.session.put(
            keys.key("tx", run=self.run, src=self.agent, dst=receiver),
            data,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        return data

    def done(self, frame: int) -> None:
        self.put("stats", protocol.Stats(self.agent, frame, "sender", {}), agent=self.agent)

    def close(self) -> None:
        self.token.undeclare()
        for sub in self._subs:
            sub.undeclare()
        self.session.close()


def _start_broker(processes, port: int, tmp_path, *, run: str, clock: str, channel: list[str]):
    proc = processes.start(
        vogs_cp_argv(
            "broker",
            "--run",
            run,
            "--clock",
            clock,
            *channel,
            "--seed",
            "11",
            "--listen",
            loopback_endpoint(port),
            "--out",
            str(tmp_path / "out"),
        ),
        name="broker",
    )
    wait_until(
        lambda: proc.poll() is not None or f"broker for run {run} up" in processes.output(proc),
        timeout_s=60.0,
        what="the broker to come up",
    )
    assert proc.poll() is None, processes.output(proc)
    return proc


def _clients(port: int, run: str) -> tuple[_Client, _Client]:
    sender, ego = (
        _Client(loopback_endpoint(port), run=run, agent="641"),
        _Client(loopback_endpoint(port), run=run, agent="650"),
    )

    # the router has seen both tokens once a liveliness query through it returns them
    def both_alive() -> bool:
        replies = sender.session.liveliness().get(keys.wildcard("alive", run=run), timeout=2.0)
        return {keys.parse("alive", str(r.ok.key_expr))["agent"] for r in replies if r.ok} >= {"641", "650"}

    wait_until(both_alive, timeout_s=10.0, what="both liveliness tokens at the router")
    return sender, ego


@pytest.mark.parametrize("channel", ["ideal", "dsrc"])
def test_virtual_clock_forwards_bytes_unchanged_and_flushes_model_outcomes(
    channel, processes, free_tcp_port, tmp_path
):
    run = f"t_{channel.replace('-', '_')}"
    broker = _start_broker(
        processes, free_tcp_port, tmp_path, run=run, clock="virtual", channel=["--channel", channel]
    )
    sender, ego = _clients(free_tcp_port, run)
    try:
        sender.beacon(frame=0, xy=(30.0, 40.0))  # 50 m from the ego
        ego.beacon(frame=0, xy=(0.0, 0.0), allowance={"641": 10**6})
        sent = [sender.packet("650", frame=0, seq=seq, n_gaussians=150 + 50 * seq) for seq in range(3)]
        sender.done(0)
        ego.done(0)
        flush = protocol.decode(ego.flush.get(timeout=EVENT_TIMEOUT_S)[1])
        received = [ego.rx.get(timeout=EVENT_TIMEOUT_S) for o in flush.outcomes if o.status == "delivered"]
    finally:
        sender.close()
        ego.close()

    assert isinstance(flush, protocol.Flush) and (flush.receiver, flush.frame) == ("650", 0)
    model = ChannelModel(preset(channel), seed=11)
    model.set_position("641", (30.0, 40.0))
    model.set_position("650", (0.0, 0.0))
    expected = [model.submit(sender="641", receiver="650", n_bytes=len(data), t_send_ns=0) for data in sent]
    assert [(o.sender, o.seq, o.bytes) for o in flush.outcomes] == [
        ("641", s, len(d)) for s, d in enumerate(sent)
    ]
    assert [o.status for o in flush.outcomes] == [f.status for f in expected]
    assert [o.latency_ms for o in flush.outcomes] == pytest.approx([f.latency_ms for f in expected])
    # every delivered packet arrives byte for byte, on rx/<receiver>/<sender>, in delivery-time order
    assert all(key == keys.key("rx", run=run, dst="650", src="641") for _, key, _, _ in received)
    assert [data for _, _, data, _ in received] == sent
    if channel == "dsrc":  # 6 Mbit/s: the packets queue behind each other
        assert [f.queue_delay_ms for f in expected][1:] == pytest.approx(
            [8 * len(sent[0]) / 6e3, 8 * (len(sent[0]) + len(sent[1])) / 6e3]
        )

    rows = [json.loads(line) for line in (tmp_path / "out" / "links.jsonl").read_text().splitlines()]
    frame_rows = [r for r in rows if r["kind"] == "frame"]
    assert [(r["sender"], r["receiver"], r["packets_offered"], r["bytes_offered"]) for r in frame_rows] == [
        ("641", "650", 3, sum(map(len, sent)))
    ]
    assert processes.output(broker).count("rejected") == 0


def test_realtime_delivers_each_packet_with_the_models_latency_and_flushes_after_the_last(processes, free_tcp_port,
                                                                                          tmp_path):
    """Values and the order of events, never the wall clock (a loaded machine delays any process): each
    packet, sent once the one before it arrived, comes once, byte for byte, carrying the model's latency (on
    the wire at 6 Mbit/s plus 20 ms, no queue); the flush lists every one as delivered with that latency. The
    senders say they are done right after the last packet, as a rule while the broker still holds it for its
    delivery time: the flush comes after it all the same."""
    run = "t_realtime"
    channel = ["--channel", "dsrc", "--latency", "20", "--jitter", "0"]
    _start_broker(processes, free_tcp_port, tmp_path, run=run, clock="realtime", channel=channel)
    sender, ego = _clients(free_tcp_port, run)
    try:
        sent, received = [], []
        for seq in range(12):
            sent.append(sender.packet("650", frame=0, seq=seq, n_gaussians=100))
            if seq < 11:
                received.append(ego.rx.get(timeout=EVENT_TIMEOUT_S))
        sender.done(0)
        ego.done(0)
        received.append(ego.rx.get(timeout=EVENT_TIMEOUT_S))
        _, flush_data = ego.flush.get(timeout=EVENT_TIMEOUT_S)
        flush = protocol.decode(flush_data)
    finally:
        sender.close()
        ego.close()
    expected_ms = [8 * len(data) / 6e3 + 20.0 for data in sent]
    assert [data for _, _, data, _ in received] == sent
    assert [attachment["latency_ms"] for _, _, _, attachment in received] == pytest.approx(expected_ms)
    assert ego.rx.empty()  # nothing delivered twice
    assert [(o.seq, o.status) for o in flush.outcomes] == [(seq, "delivered") for seq in range(12)]
    assert [o.latency_ms for o in flush.outcomes] == pytest.approx(expected_ms)
    # after the last delivery, though the senders were done before it: the broker's flush time against its delivery
    # times (the order in which two subscriptions' callbacks run is not Zenoh's to keep: on a loaded machine the
    # flush was counted first although published after; the ego waits for such packets, DELIVERED_WAIT_S)
    last_delivery_ns = max(attachment["t_delivery_ns"] for _, _, _, attachment in received)
    assert flush.t_flush_ns >= last_delivery_ns


def test_a_broker_whose_launcher_never_came_stops_after_the_launcher_timeout(processes, free_tcp_port, tmp_path,
                                                                            zenoh_shm_guard):
    """A launcher that died before its liveliness token came can neither end the run nor be seen going: a broker
    started on another host through --host-prefix would listen for ever. --launcher-timeout bounds that."""
    broker = _start_broker(processes, free_tcp_port, tmp_path, run="t_nolauncher", clock="virtual",
                           channel=["--launcher-timeout", "1"])
    assert broker.wait(timeout=30.0) == 0, processes.output(broker)
    assert "no launcher came within 1 s" in processes.output(broker)
    assert zenoh_shm_guard.new_files() == []


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_broker_shuts_down_cleanly_on_signals(sig, processes, free_tcp_port, tmp_path, zenoh_shm_guard):
    broker = _start_broker(processes, free_tcp_port, tmp_path, run="t_sig", clock="virtual", channel=[])
    broker.send_signal(sig)
    assert broker.wait(timeout=20.0) == 0, processes.output(broker)
    assert zenoh_shm_guard.new_files() == []
    assert "closed" in processes.output(broker)


def test_sigusr1_prints_every_threads_stack_and_the_broker_goes_on(processes, free_tcp_port, tmp_path,
                                                                     zenoh_shm_guard):
    """`kill -USR1` (what the integration tests send a run that hangs) dumps the stacks into the process's
    log; the broker keeps running and still shuts down cleanly."""
    import time

    broker = _start_broker(processes, free_tcp_port, tmp_path, run="t_usr1", clock="virtual", channel=[])
    broker.send_signal(signal.SIGUSR1)
    deadline = time.monotonic() + 10.0
    while "most recent call first" not in processes.output(broker) and time.monotonic() < deadline:
        time.sleep(0.1)
    out = processes.output(broker)
    assert "most recent call first" in out and "in _work" in out, out[-2000:]  # the broker's worker thread too
    assert broker.poll() is None
    broker.send_signal(signal.SIGTERM)
    assert broker.wait(timeout=20.0) == 0, processes.output(broker)
    assert zenoh_shm_guard.new_files() == []


def test_the_broker_loads_neither_torch_nor_numba():
    """It routes packets by their headers: importing what it runs, and decoding headers, beacons and
    Stats, must not load the payload codecs (about 2 s of CPU at every run's start)."""
    import subprocess
    import sys

    code = ("import sys, numpy as np; import vogs_cp.broker.cli, vogs_cp.broker.process; from vogs_cp import protocol; "
            "b = protocol.PoseBeacon('a', 1, 5, np.eye(4), (-1, -1, -1), (1, 1, 1), {}); "
            "m = protocol.decode(protocol.encode(b)); assert m.frame == 1; "
            "s = protocol.decode(protocol.encode(protocol.Stats('a', 1, 'sender', {'x': 1.0}))); "
            "print('torch' in sys.modules, 'numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "False"]
