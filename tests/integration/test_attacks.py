"""A rogue local client against a live run (virtual clock): forged control messages and packets change
nothing and are counted; an insider holding one sender's login and key changes nothing either, because the
router's access control drops what it puts on keys not its own (and without that access control its packets
would be fused); a client without the run's Zenoh login cannot connect; a flood of far-future frames does not
grow the broker or the ego; a launcher killed with SIGKILL takes every child with it."""

from __future__ import annotations

import json
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import zenoh
from proc_helpers import pid_alive
from test_run import _strip_wall
from test_runtime import SLOW_CAV_ENV, late_start_hook

from vogs_cp import protocol
from vogs_cp.broker.zenoh_config import make_config
from vogs_cp.protocol import keys

pytestmark = pytest.mark.integration
FRAMES = 10


def wait_for_run_json(out: Path, proc, timeout_s: float = 180.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if (out / "run.json").exists():
            return json.loads((out / "run.json").read_text())
        assert proc.poll() is None, "the run ended before it wrote run.json"
        time.sleep(0.1)
    raise AssertionError("no run.json")


def credentials(run: dict, identity: str) -> protocol.Credentials:
    return protocol.read_credentials(path=Path(run["secrets_dir"]) / f"{identity}.json")


def rogue_session(run: dict, *, login: bool = True, identity: str | None = None) -> zenoh.Session:
    """A client on the run's router: with the Zenoh login of ``identity`` (default the ego's), or none."""
    creds = credentials(run, identity or run["ego"])
    config = make_config(mode="client", connect=[run["zenoh_endpoint"]], auth=creds.zenoh_auth if login else None)
    config.insert_json5("connect/timeout_ms", "3000")
    return zenoh.open(config)


def access_control_off(tmp_path: Path) -> tuple[str, str]:
    """The flags of a run whose router lets every login publish anywhere: a --zenoh-config file that sets
    Zenoh's access control itself (allow all) keeps the run's own away, so only the signatures stand."""
    path = tmp_path / "allow-all.json5"
    path.write_text('{ access_control: { enabled: true, default_permission: "allow", rules: [], subjects: [], '
                    'policies: [] } }\n')
    return "--zenoh-config", str(path)


class Forger(threading.Thread):
    """Publishes forgeries of every control kind and re-signed or tampered copies of real packets."""

    def __init__(self, session: zenoh.Session, run: dict) -> None:
        super().__init__(daemon=True)
        self.session, self.stop = session, threading.Event()
        self.rid, self.ego = run["run_id"], run["ego"]
        self.sender = next(a for a in run["agents"] if a != self.ego)
        self.fake = {i: protocol.Signer(i, protocol.generate_keypair()[0])
                     for i in (*run["agents"], protocol.LAUNCHER_ID, protocol.BROKER_ID)}
        self.copied = 0
        self._sub = session.declare_subscriber(keys.wildcard("tx", run=self.rid), self._copy)

    def _put(self, name: str, data: bytes, **fields: str) -> None:
        self.session.put(keys.key(name, run=self.rid, **fields), data)

    def _copy(self, sample: zenoh.Sample) -> None:
        """A real packet's copy re-signed with a stranger's key, on tx and straight onto rx."""
        data = sample.payload.to_bytes()
        message = protocol.decode(data)
        if self.copied > 40:
            return
        forged = protocol.encode(message, signer=self.fake[message.sender])
        self._put("tx", forged, src=message.sender, dst=message.receiver)
        self._put("rx", forged, dst=message.receiver, src=message.sender)
        tampered = bytearray(data)
        tampered[-70] ^= 1
        self._put("rx", bytes(tampered), dst=message.receiver, src=message.sender)
        self.copied += 1

    def run(self) -> None:
        roi = ((-20.0, -20.0, -2.3), (20.0, 20.0, 0.9))
        far = np.eye(4)
        far[0, 3] = 5000.0
        while not self.stop.is_set():
            for frame in range(FRAMES):
                for signer in (None, self.fake[self.sender]):
                    stats = protocol.Stats(self.sender, frame, "sender", {})
                    self._put("stats", protocol.encode(stats, signer=signer), agent=self.sender)
                    done = protocol.Stats(self.ego, frame, "ego", {})
                    self._put("stats", protocol.encode(done, signer=signer and self.fake[self.ego]), agent=self.ego)
                flush = protocol.Flush(self.ego, frame, 0, ())
                self._put("flush", protocol.encode(flush, signer=self.fake[protocol.BROKER_ID]), dst=self.ego)
                beacon = protocol.PoseBeacon(self.ego, frame, frame * 100_000_000, far, *roi, {})
                self._put("beacon", protocol.encode(beacon, signer=self.fake[self.ego]), agent=self.ego)
                tick = protocol.Clock(frame + 1, (frame + 1) * 100_000_000)
                self._put("clock", protocol.encode(tick, signer=self.fake[protocol.LAUNCHER_ID]))
            time.sleep(0.05)


@dataclass
class Clean:
    """The run every attacked run of this module is held to: seed 5, FRAMES frames, no attack, the router's
    access control off (the rows do not depend on it: the insider's run without it gives them too), with its
    broker's resident memory sampled."""

    rows: list[dict]
    summary: dict
    run: dict
    broker_peak_mb: float


@pytest.fixture(scope="module")
def clean(module_runner) -> Clean:
    proc, out = module_runner.start("--frames", str(FRAMES), "--seed", "5", *access_control_off(module_runner.tmp_path),
                                    name="clean")
    run = wait_for_run_json(out, proc)
    sampler = RssSampler(run["broker_pid"])
    sampler.start()
    proc.wait(timeout=300)
    sampler.stop.set()
    sampler.join(timeout=5)
    assert proc.returncode == 0, (module_runner.tmp_path / "clean.log").read_text(errors="replace")[-3000:]
    rows = [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines()]
    return Clean(rows, json.loads((out / "summary.json").read_text()), run, max(sampler.samples))


def test_forgeries_change_nothing_and_are_counted(runner, clean):
    """The signatures alone: the router's access control is off (see ``access_control_off``), so every forgery
    on every key reaches the process that verifies it."""
    off = access_control_off(runner.tmp_path)
    proc, out = runner.start("--frames", str(FRAMES), "--seed", "5", *off, name="attacked")
    run = wait_for_run_json(out, proc)
    session = rogue_session(run)
    forger = Forger(session, run)
    forger.start()
    try:
        proc.wait(timeout=240)
    finally:
        forger.stop.set()
        forger.join(timeout=5)
        session.close()
    log = (runner.tmp_path / "attacked.log").read_text()
    assert proc.returncode == 0, log[-3000:]
    attacked = json.loads((out / "summary.json").read_text())
    rows = [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines()]
    assert _strip_wall(rows) == _strip_wall(clean.rows)
    assert forger.copied > 0
    dropped = attacked["dropped_by_reason"]
    for reason in ("stats/unsigned", "stats/signature", "flush/signature", "beacon/signature", "clock/signature",
                   "rx/unsealed", "tx/signature"):  # on rx: no broker's seal, so refused before its signature
        assert dropped.get(reason, 0) > 0, (reason, dropped)
    for key in ("iou", "miou", "packets_by_status", "mean_bytes_per_message"):
        assert attacked[key] == clean.summary[key]


class Insider(threading.Thread):
    """A process holding one sender's credentials (its Zenoh login and its signing key): it republishes its own
    genuine flushes on the ego's ``flush`` key, puts packets it signs itself straight onto ``rx/<ego>/<sender>``
    ahead of the channel model, and declares the ego's, another sender's and a stranger's liveliness tokens."""

    def __init__(self, session: zenoh.Session, run: dict, sender: str) -> None:
        super().__init__(daemon=True)
        self.session, self.stop = session, threading.Event()
        self.rid, self.ego, self.sender = run["run_id"], run["ego"], sender
        signer = credentials(run, sender).signer
        roi = ((-20.0, -20.0, -2.3), (20.0, 20.0, 0.9))
        self.packets = [protocol.encode(protocol.GaussianPacket(sender, self.ego, f, f, f * 100_000_000, np.eye(4),
                                                                *roi, protocol_gaussians(50)), signer=signer)
                        for f in range(FRAMES)]
        self.republished = 0
        self._sub = session.declare_subscriber(keys.key("flush", run=self.rid, dst=sender), self._republish)
        others = [a for a in run["agents"] if a not in (self.ego, sender)]
        self._tokens = [session.liveliness().declare_token(keys.key("alive", run=self.rid, agent=a))
                        for a in (self.ego, *others, "2000")]

    def _republish(self, sample: zenoh.Sample) -> None:
        self.session.put(keys.key("flush", run=self.rid, dst=self.ego), sample.payload.to_bytes())
        self.republished += 1

    def run(self) -> None:
        while not self.stop.is_set():
            for data in self.packets:
                self.session.put(keys.key("rx", run=self.rid, dst=self.ego, src=self.sender), data)
            time.sleep(0.05)


def _attacked_by_an_insider(runner, name: str, *flags: str, once_running: bool = False
                            ) -> tuple[dict, list[dict], Insider]:
    """``once_running``: the insider starts after the first row, not as soon as the router is up."""
    proc, out = runner.start("--frames", str(FRAMES), "--seed", "5", *flags, name=name)
    run = wait_for_run_json(out, proc)
    while once_running and not (out / "frames.jsonl").exists():
        assert proc.poll() is None, (runner.tmp_path / f"{name}.log").read_text()[-3000:]
        time.sleep(0.05)
    sender = next(a for a in run["agents"] if a != run["ego"])
    session = rogue_session(run, identity=sender)
    insider = Insider(session, run, sender)
    insider.start()
    try:
        proc.wait(timeout=240)
    finally:
        insider.stop.set()
        insider.join(timeout=5)
        session.close()
    assert proc.returncode == 0, (runner.tmp_path / f"{name}.log").read_text()[-3000:]
    rows = [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines()]
    return json.loads((out / "summary.json").read_text()), rows, insider


def test_an_insider_with_one_senders_login_changes_nothing_the_router_drops_it(runner, clean):
    summary, rows, insider = _attacked_by_an_insider(runner, "insider")
    assert insider.republished > 0  # it heard its own flushes, and put every one on the ego's key
    assert _strip_wall(rows) == _strip_wall(clean.rows)
    assert summary["dropped_by_reason"] == {}  # the router dropped all of it: no process even saw it
    # Without the router's access control the same insider reaches the ego, and the ego's own checks hold: its
    # packets on rx carry no seal of the broker's (refused as unsealed, before their signature and replay state,
    # so the broker's delivery of the real packet is taken; before the seal they were fused in place of the real
    # ones), and the receiver check stops the flushes. It starts once the frames run: before, its spoofed tokens
    # of the ego and a sender tell the launcher they are ready while they are still loading, and the clock ticks
    # no one hears stall the run (seen here).
    summary, rows, insider = _attacked_by_an_insider(runner, "insider-no-acl", *access_control_off(runner.tmp_path),
                                                     once_running=True)
    assert _strip_wall(rows) == _strip_wall(clean.rows)
    assert summary["dropped_by_reason"].get("flush/wrong_receiver", 0) > 0, summary["dropped_by_reason"]
    assert summary["dropped_by_reason"].get("rx/unsealed", 0) > 0, summary["dropped_by_reason"]


def test_a_client_without_the_runs_login_cannot_connect(runner):
    proc, out = runner.start("--frames", "4", name="locked")
    run = wait_for_run_json(out, proc)
    with pytest.raises(zenoh.ZError):
        rogue_session(run, login=False)
    assert proc.wait(timeout=240) == 0
    summary = json.loads((out / "summary.json").read_text())  # the broker counted the refusal (broker.zenoh_log)
    # one refusal or more: the client retries within its connect timeout
    assert summary["dropped_by_process"].get("broker", {}).get("login/no_login", 0) >= 1, summary["dropped_by_process"]
    assert "the router refused a Zenoh login: the client presented no login" in (out / "logs" / "broker.log").read_text()


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError(f"no VmRSS for {pid}")


def test_a_flood_of_far_future_frames_leaves_memory_flat(runner):
    # the processes' bounded state, not the router's access control (which drops the rx half at the router)
    proc, out = runner.start("--frames", "40", *access_control_off(runner.tmp_path), name="flood")
    run = wait_for_run_json(out, proc)
    while not (out / "frames.jsonl").exists():  # the run is in its frames: every process is up
        assert proc.poll() is None
        time.sleep(0.1)
    session = rogue_session(run)
    sender = next(a for a in run["agents"] if a != run["ego"])
    pids = {"broker": run["broker_pid"], "ego": run["agents"][run["ego"]]}
    before = {name: _rss_mb(pid) for name, pid in pids.items()}
    signer = protocol.Signer(sender, protocol.generate_keypair()[0])
    gaussians = protocol_gaussians(10_000)
    for seq in range(300):  # about 1 MB each, 300 MB in all
        body = protocol.GaussianPacket(sender, run["ego"], 999_999, seq, 0, np.eye(4), (-20.0, -20.0, -2.3),
                                       (20.0, 20.0, 0.9), gaussians)
        data = protocol.encode(body, signer=signer)
        session.put(keys.key("tx", run=run["run_id"], src=sender, dst=run["ego"]), data)
        session.put(keys.key("rx", run=run["run_id"], dst=run["ego"], src=sender), data)
    time.sleep(3.0)  # let both processes drain their queues
    after = {name: _rss_mb(pid) for name, pid in pids.items() if Path(f"/proc/{pid}").exists()}
    session.close()
    assert proc.wait(timeout=300) == 0, (runner.tmp_path / "flood.log").read_text()[-3000:]
    for name, mb in after.items():
        assert mb - before[name] < 60, (name, before[name], mb)
    dropped = json.loads((out / "summary.json").read_text())["dropped_by_reason"]
    assert dropped.get("tx/signature", 0) + dropped.get("tx/out_of_window", 0) >= 1, dropped


class RssSampler(threading.Thread):
    """Samples one process's resident memory (VmRSS, MB) every 50 ms until stopped."""

    def __init__(self, pid: int) -> None:
        super().__init__(daemon=True)
        self.pid, self.stop, self.samples = pid, threading.Event(), [_rss_mb(pid)]

    def run(self) -> None:
        while not self.stop.wait(0.05):
            try:
                self.samples.append(_rss_mb(self.pid))
            except (OSError, AssertionError):  # the process is gone
                return


# Issue 33: 150 far-future 32 MB packets on tx took the broker from 65 to 2,340 MB (here, before the bounds: 63 to
# 2,022 MB at the peak, 1,195 MB after). Taking in one such message still costs several copies of it at once
# (Zenoh's reassembly, zenoh-python's contiguous copy, the bytes the broker peeks at), which the broker's one
# malloc arena (``broker.process.limit_malloc_arenas``) keeps for the next: it grows once, by about two flood
# messages, not with the flood's length (measured: 64 MB at most without the flood, 135 MB with it, 1 MB of that
# after the first 25 packets).
FLOOD_PACKETS, FLOOD_MB = 150, 32
FLOOD_LEAST = 50  # packets the run takes before its frames start (1.6 GB; the ego's start waits for them)
FLOOD_GROWTH_MB = 100  # at most, over the broker's peak in the same run without the flood
FLOOD_PLATEAU_MB = FLOOD_MB  # at most, from the peak over the first 25 packets (0.8 GB) to the peak over all


def test_a_flood_of_oversized_far_future_packets_keeps_the_broker_flat(runner, clean):
    """Up to 150 packets of about 32 MB each (frame 999999, signed with a stranger's key) on one sender's tx key,
    put as fast as the router takes them (congestion control BLOCK) from the moment the broker listens until the
    run's last row, and two longer than any packet may be (the second past Zenoh's largest message too): the
    broker refuses them on arrival, on their length or, read unverified (``peek_header``), their frame, before any
    signature is checked, and its inbound queue is bounded. Its resident memory (sampled every 50 ms) peaks at
    most ``FLOOD_GROWTH_MB`` over its peak in the same run without the flood and grows no more after the first 25
    packets; the rows equal the clean run's, and every refusal is counted."""
    from vogs_cp.broker.zenoh_config import MAX_ZENOH_MESSAGE_BYTES

    off = access_control_off(runner.tmp_path)  # the broker's own bounds, not the router's access control
    args = ("--frames", str(FRAMES), "--seed", "5", *off)
    clean_rows, clean_peak, clean_run = clean.rows, clean.broker_peak_mb, clean.run

    gate = runner.tmp_path / "flood-in"  # the ego is ready only once the flood's least is in: a run as fast as
    (runner.tmp_path / "hook").mkdir()  # the agents' start is no shorter than the flood then
    hook = late_start_hook(runner.tmp_path / "hook", until=gate)
    proc, out = runner.start(*args, name="flood", env={**hook, SLOW_CAV_ENV: clean_run["ego"]})
    run = wait_for_run_json(out, proc)  # the broker listens; the agents may still load their models
    sender = next(a for a in run["agents"] if a != run["ego"])
    stranger = protocol.Signer(sender, protocol.generate_keypair()[0])
    n = FLOOD_MB * 1_000_000 // protocol.bytes_per_gaussian("f32")
    body = protocol.GaussianPacket(sender, run["ego"], 999_999, 999_999, 0, np.eye(4), (-20.0, -20.0, -2.3),
                                   (20.0, 20.0, 0.9), protocol_gaussians(n))
    data = protocol.encode(body, signer=stranger)
    oversized = {10: bytes(protocol.MAX_MESSAGE_BYTES + 1), 20: bytes(MAX_ZENOH_MESSAGE_BYTES + 1)}  # Zenoh drops
    # the second itself: the broker never sees it
    sampler = RssSampler(run["broker_pid"])
    sampler.start()
    session = rogue_session(run)
    sent, early_peak = 0, None
    try:
        tx = session.declare_publisher(keys.key("tx", run=run["run_id"], src=sender, dst=run["ego"]),
                                       congestion_control=zenoh.CongestionControl.BLOCK)
        rows_path = out / "frames.jsonl"
        for i in range(FLOOD_PACKETS):  # until the last row: the broker takes all of it before it closes
            if proc.poll() is not None or (rows_path.exists()
                                           and len(rows_path.read_text().splitlines()) >= len(clean_rows)):
                break
            tx.put(oversized.get(i, data))
            sent += 1
            if sent == 25:
                early_peak = max(sampler.samples)
            if sent == FLOOD_LEAST:
                gate.touch()
        time.sleep(1.0)  # the broker is done with what it took
        samples = list(sampler.samples)
    finally:
        gate.touch()
        session.close()
        assert proc.wait(timeout=300) == 0, (runner.tmp_path / "flood.log").read_text()[-3000:]
        sampler.stop.set()
        sampler.join(timeout=5)
    assert sent >= FLOOD_LEAST, f"the run ended after {sent} of the flood's packets: too few to tell"
    peak = max(samples)
    print(f"broker VmRSS: {clean_peak:.0f} MB at most without the flood; with it {samples[0]:.0f} MB before, "
          f"{early_peak:.0f} MB at most over the first 25 of {sent} packets, {peak:.0f} MB at most over all, "
          f"{samples[-1]:.0f} MB after ({len(samples)} samples)")
    assert peak - clean_peak < FLOOD_GROWTH_MB, (clean_peak, samples[0], early_peak, peak, samples[-1])
    assert peak - early_peak < FLOOD_PLATEAU_MB, (clean_peak, samples[0], early_peak, peak, samples[-1])
    rows = [json.loads(line) for line in rows_path.read_text().splitlines()]
    assert _strip_wall(rows) == _strip_wall(clean_rows)
    dropped = json.loads((out / "summary.json").read_text())["dropped_by_process"].get("broker", {})
    # what reached the broker is counted, none of it as a signature it checked (summary.json has the broker's
    # counts as it ended); the flooder's last puts may die with its session, so the count is at most what it sent
    # (a fresh clone's CI counted 105 of 115 once)
    refused = dropped.get("tx/out_of_window", 0) + dropped.get("tx/queue_full", 0)
    assert sent // 2 <= refused <= sent - 2, (sent, dropped)
    assert dropped.get("tx/too_large", 0) <= 1 and "tx/signature" not in dropped, dropped


def protocol_gaussians(n: int):
    import torch

    from vogs_cp_core import Gaussians

    sem = torch.zeros(n, 13)
    sem[:, 4] = 1.0
    return Gaussians(torch.zeros(n, 3), torch.full((n, 3), 0.3), torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
                     torch.full((n,), 0.5), sem)


def _parent(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])


def test_killing_the_launcher_with_sigkill_stops_every_child(runner):
    proc, out = runner.start("--frames", "20", name="orphans")
    run = wait_for_run_json(out, proc)
    pids = [run["broker_pid"], *run["agents"].values()]
    pids += {_parent(pid) for pid in run["agents"].values()} - {proc.pid}  # the fork server (agents/launch/forked.py)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline and any(pid_alive(p) for p in pids):
        time.sleep(0.1)
    assert [p for p in pids if pid_alive(p)] == []


def test_no_sign_keeps_the_routers_login(runner):
    """--no-sign switches the signatures off, not the login: a client without it still cannot connect."""
    proc, out = runner.start("--frames", "4", "--no-sign", name="unsigned")
    run = wait_for_run_json(out, proc)
    assert run["registry"] is None and run["secrets_dir"]
    with pytest.raises(zenoh.ZError):
        rogue_session(run, login=False)
    assert proc.wait(timeout=240) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is True and summary["packets_by_status"]["fused"] > 0


def test_no_login_is_refused_while_the_run_is_signed_and_said_loudly_without():
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", "vogs_cp", "run", "--no-login", "--out", "unused"],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "--no-login needs --no-sign too" in done.stderr
