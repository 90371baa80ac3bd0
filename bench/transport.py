"""Transport benchmarks: what the broker adds on top of Zenoh, as JSON lines.

    .venv/bin/python bench/transport.py [--only NAME] [--n N]

- ``broker_added_latency_ms`` (median and p99): 1 MB GaussianPackets, `ideal` channel, real-time
  clock. The same sender process puts, alternately, the same bytes directly on the receiver's ``rx``
  key (routed by the Zenoh router only) and on ``tx`` (through the broker's channel logic); the
  receiver process measures put-to-arrival on the shared wall clock. Added = via broker - direct.
- ``broker_packets_per_s``: 100 kB packets put back to back through the broker.
- ``ego_frame_ms`` (decode, fuse, splat, score and total): the ego's per-frame work, in process on
  one thread, for 25,600 ego Gaussians plus 3 signed f32 packets of 8,000 Gaussians each.
- ``agent_frame_ms``: a frame YAML parsed by PyYAML vs read from the msgpack cache, and the oracle
  fit's torch reference vs its compiled backend (with ``agent_frame_speedup`` ratios).
- ``realtime_factor``: simulated seconds per wall second over the frames of a `vogs-cp run` (virtual
  clock, no recording; process start-up excluded), the median of ``--runs`` runs, with min and max, for
  the default run (the shipped learned encoder and fusion) and the oracle run (oracle encoder,
  zero-shot), each named in its row; ``realtime_factor_recording`` is the same with the Rerun
  recording on. Each row's ``cpu_ms_per_frame`` (Linux) is the median CPU a frame cost the egos, the
  senders, the broker and all of them (summary.json's ``cpu_ms_per_frame``): a run on C cores cannot
  pass C x 100 ms / total.
- ``realtime_clock``: the default run (learned encoder and fusion) under ``--clock realtime`` at speed 1, beside
  the same run under the virtual clock and the oracle run (the machine's state) in the same round robin,
  ``--runs`` times: ``realtime_frames_with_collaboration`` (ego frames scored with at least one packet fused;
  goal 0.9), ``realtime_packets_fused`` (packets fused of those expected from in-range peers, goal 0.8),
  ``realtime_miou_gap`` (the virtual clock's mean per-frame collaborative mIoU minus the real-time clock's,
  on the frames the real-time run scored; goal <= 1.0), each a median with min and max;
  ``realtime_5cav``: a generated 5-CAV town (seed 7, the default scenario's image size) under ``--clock
  realtime``: frames with collaboration, packets fused, CPU per frame by role. The real-time runs are the
  default's (``--fallback auto``: an agent that falls behind encodes with ``fast``; ``fallback_share`` is
  the share of frames each role encoded so), then again with ``--fallback none`` (rows with ``fallback``
  null), in the same round. With ``--ckpt``, the real-time, virtual and 5-CAV runs of that checkpoint join
  each round and give the same rows again, each row naming its ``checkpoint``.
- ``core_sharing``: what a second core adds to this machine's vector work. One fixed workload (``splat``:
  the compiled splat kernel on 4,800 seeded Gaussians, as ``ego_frame_ms``'s; ``conv``: the image backbone
  of the encoder's configuration on 4 random camera frames; ``python``: a pure-Python loop, the control)
  runs in one process alone, then in two processes at once, each on one thread, round robin ``--runs`` times;
  ``value`` is the throughput of the two in units of one process alone (2 x alone / together: 2.0 when the
  two cores are independent, 1.0 when the second adds nothing). A run's ``cpu_ms_per_frame`` counts
  the time a process held a core, not what the core did: where a second busy core slows the first, the
  same frame costs more CPU time when every core is busy.

Figures are wall-clock measurements on a shared machine: compare within one run, not across runs.
``MEASUREMENTS`` lists the benchmark functions; each takes the parsed arguments and returns metric dicts.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import queue
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from vogs_cp.agents.launch.cputime import machine
from vogs_cp.protocol.names import REALTIME, VIRTUAL

log = logging.getLogger("bench.transport")
MACHINE = machine()  # CPU model, vector extension, cores: in every row

RUN = "bench"
SENDER, RECEIVER = "641", "650"
ROI_MIN, ROI_MAX = (-20.0, -20.0, -2.3), (20.0, 20.0, 0.9)
BYTES_PER_GAUSSIAN_F32 = 96
WARMUP = 5  # first iterations of every path, not scored


def _packet_bytes(*, seq: int, target_bytes: int) -> bytes:
    """An encoded f32 GaussianPacket of about ``target_bytes`` (header included)."""
    import numpy as np
    import torch

    from vogs_cp import protocol
    from vogs_cp_core import Gaussians

    n = max(1, target_bytes // BYTES_PER_GAUSSIAN_F32)
    gen = torch.Generator().manual_seed(seq)
    lo, hi = torch.tensor(ROI_MIN), torch.tensor(ROI_MAX)
    rotations = torch.zeros(n, 4)
    rotations[:, 0] = 1.0
    gaussians = Gaussians(
        means=lo + torch.rand(n, 3, generator=gen) * (hi - lo),  # [n, 3]
        scales=torch.full((n, 3), 0.5),
        rotations=rotations,  # [n, 4]
        opacities=torch.full((n,), 0.5),
        semantics=torch.full((n, 13), 1.0 / 13),
    )
    message = protocol.GaussianPacket(SENDER, RECEIVER, 0, seq, 0, np.eye(4), ROI_MIN, ROI_MAX, gaussians)
    return protocol.encode(message)


def _open_client(endpoint: str):
    import zenoh

    from vogs_cp.broker.zenoh_config import make_config

    return zenoh.open(make_config(mode="client", connect=[endpoint]))


# --- the sender process ----------------------------------------------------------------------
def _sender_main(args: argparse.Namespace) -> int:
    """Put packets as told and print one JSON object {seq: t_put_ns} when done."""
    import zenoh

    from vogs_cp import protocol
    from vogs_cp.protocol import keys

    session = _open_client(args.endpoint)
    block = zenoh.CongestionControl.BLOCK
    tx = session.declare_publisher(
        keys.key("tx", run=RUN, src=SENDER, dst=RECEIVER), congestion_control=block
    )
    rx = session.declare_publisher(
        keys.key("rx", run=RUN, dst=RECEIVER, src=SENDER), congestion_control=block
    )
    token = session.liveliness().declare_token(keys.key("alive", run=RUN, agent=SENDER))
    template = _packet_bytes(seq=0, target_bytes=args.bytes)
    put_ns: dict[int, int] = {}
    if args.mode == "latency":
        # seq 2i: direct, 2i + 1: via the broker; the bytes differ only in the header's seq
        for i in range(args.n + WARMUP):
            for seq, publisher in ((2 * i, rx), (2 * i + 1, tx)):
                data = _with_seq(template, seq)
                put_ns[seq] = time.time_ns()
                publisher.put(data)
                time.sleep(args.gap_ms / 1e3)  # pacing, so that no packet queues behind another
    else:
        datas = [_with_seq(template, seq) for seq in range(args.n)]
        for seq, data in enumerate(datas):
            put_ns[seq] = time.time_ns()
            tx.put(data)
    session.put(
        keys.key("stats", run=RUN, agent=SENDER),
        protocol.encode(protocol.Stats(SENDER, 0, "sender", {})),
        congestion_control=block,
    )
    print(json.dumps(put_ns), flush=True)
    time.sleep(args.linger_s)  # keep the session until the receiver has everything
    token.undeclare()
    session.close()
    return 0


def _with_seq(template: bytes, seq: int) -> bytes:
    """``template`` re-encoded with another seq (cheap enough off the timed path)."""
    from vogs_cp import protocol

    packet = protocol.decode(template)
    return protocol.encode(
        protocol.GaussianPacket(
            packet.sender,
            packet.receiver,
            packet.frame,
            seq,
            packet.t_capture_ns,
            packet.sender_pose,
            packet.roi_min,
            packet.roi_max,
            packet.gaussians,
        )
    )


# --- the receiver (this process) ----------------------------------------------------------
def _with_broker_and_sender(
    *, mode: str, n: int, n_bytes: int, gap_ms: float = 0.0, timeout_s: float = 120.0
) -> tuple[dict[int, int], dict[int, int]]:
    """Start a realtime `ideal` broker and a sender process; return ({seq: t_put}, {seq: t_arrival})."""
    from vogs_cp import protocol
    from vogs_cp.broker.zenoh_config import free_port, loopback_endpoint
    from vogs_cp.protocol import keys

    endpoint = loopback_endpoint(free_port())
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    broker_cmd = [
        sys.executable,
        "-m",
        "vogs_cp",
        "broker",
        "--run",
        RUN,
        "--clock",
        REALTIME,
        "--channel",
        "ideal",
        "--listen",
        endpoint,
        "--log-level",
        "WARNING",
    ]
    broker = subprocess.Popen(broker_cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    sender = None
    try:
        session = _connect_when_listening(endpoint, broker)
        arrivals: queue.SimpleQueue = queue.SimpleQueue()
        sub = session.declare_subscriber(
            keys.wildcard("rx", run=RUN, dst=RECEIVER),
            lambda s: arrivals.put((time.time_ns(), s.payload.to_bytes())),
        )
        expected = 2 * (n + WARMUP) if mode == "latency" else n
        sender_cmd = [
            sys.executable,
            str(Path(__file__).resolve()),
            "--sender",
            "--endpoint",
            endpoint,
            "--mode",
            mode,
            "--n",
            str(n),
            "--bytes",
            str(n_bytes),
            "--gap-ms",
            str(gap_ms),
        ]
        sender = subprocess.Popen(sender_cmd, env=env, stdout=subprocess.PIPE, text=True)
        arrival_ns: dict[int, int] = {}
        deadline = time.monotonic() + timeout_s
        while len(arrival_ns) < expected:
            left = deadline - time.monotonic()
            if left <= 0:
                raise RuntimeError(
                    f"only {len(arrival_ns)} of {expected} packets arrived in {timeout_s:.0f} s"
                )
            try:
                t, data = arrivals.get(timeout=left)
            except queue.Empty:
                continue
            arrival_ns[protocol.peek_header(data).seq] = t
        put_ns = {int(k): v for k, v in json.loads(sender.stdout.readline()).items()}
        sub.undeclare()
        session.close()
        return put_ns, arrival_ns
    finally:
        from vogs_cp.agents.launch.children import stop_processes

        stop_processes([(name, p) for name, p in (("sender", sender), ("broker", broker)) if p is not None],
                       timeout_s=10, group=False)


def _connect_when_listening(endpoint: str, broker: subprocess.Popen, timeout_s: float = 60.0):
    import zenoh

    deadline = time.monotonic() + timeout_s
    while True:
        if broker.poll() is not None:
            raise RuntimeError(f"the broker exited: {broker.stderr.read().decode(errors='replace')}")
        try:
            return _open_client(endpoint)
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)  # the router is still starting: nothing to wait on but its port


def _percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q / 100 * (len(ordered) - 1)))]


def broker_added_latency(args: argparse.Namespace) -> list[dict]:
    n, n_bytes = args.n, 1_000_000
    put_ns, arrival_ns = _with_broker_and_sender(mode="latency", n=n, n_bytes=n_bytes, gap_ms=20.0)
    scored = range(WARMUP, n + WARMUP)
    direct = [(arrival_ns[2 * i] - put_ns[2 * i]) / 1e6 for i in scored]
    broker = [(arrival_ns[2 * i + 1] - put_ns[2 * i + 1]) / 1e6 for i in scored]
    context = {
        "unit": "ms",
        "n": n,
        "packet_bytes": n_bytes,
        "channel": "ideal",
        "clock": REALTIME,
        "cores": os.cpu_count(),
    }
    rows = []
    for stat, fn in (("median", statistics.median), ("p99", lambda v: _percentile(v, 99))):
        rows.append(
            {
                "metric": "broker_added_latency_ms",
                "value": round(fn(broker) - fn(direct), 3),
                "stat": stat,
                "direct_ms": round(fn(direct), 3),
                "via_broker_ms": round(fn(broker), 3),
                **context,
            }
        )
    return rows


def broker_packets_per_s(args: argparse.Namespace) -> list[dict]:
    n, n_bytes = max(args.n * 4, 100), 100_000
    put_ns, arrival_ns = _with_broker_and_sender(mode="throughput", n=n, n_bytes=n_bytes)
    span_s = (max(arrival_ns.values()) - min(put_ns.values())) / 1e9
    return [
        {
            "metric": "broker_packets_per_s",
            "value": round(n / span_s, 1),
            "unit": "packets/s",
            "n": n,
            "packet_bytes": n_bytes,
            "mbit_per_s": round(8 * n * n_bytes / span_s / 1e6, 1),
            "channel": "ideal",
            "clock": REALTIME,
            "cores": os.cpu_count(),
        }
    ]


def _random_gaussians(n: int, *, seed: int, grid):
    import torch

    from vogs_cp_core import Gaussians, random_quaternions

    gen = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(grid.range_min), torch.tensor(grid.range_max)
    means = lo + torch.rand(n, 3, generator=gen) * (hi - lo)
    scales = torch.exp(torch.empty(n, 3).uniform_(math.log(0.08), math.log(0.6), generator=gen))
    semantics = torch.softmax(torch.randn(n, 13, generator=gen) * 3, dim=1)
    semantics[:, 12] = 0
    opacities = torch.rand(n, generator=gen).clamp_min(0.05)
    return Gaussians(means, scales, random_quaternions(n, generator=gen), opacities, semantics)


def ego_frame_ms(args: argparse.Namespace) -> list[dict]:
    import torch

    from vogs_cp import protocol
    from vogs_cp.agents.runtime.ego import Arrivals, EgoFrameCloser, OwnFrame
    from vogs_cp.agents.runtime.inbox import ArrivedPacket
    from vogs_cp.agents.runtime.models import Fusion
    from vogs_cp_core import VoxelGrid

    torch.set_num_threads(1)
    grid = VoxelGrid()
    own = _random_gaussians(25_600, seed=0, grid=grid)
    registry = protocol.KeyRegistry()
    signers = {}
    for sender in ("1", "2", "3"):
        private, public = protocol.generate_keypair()
        registry.add(sender, public)
        signers[sender] = protocol.Signer(sender, private)
    gt = torch.randint(0, 14, grid.shape, generator=torch.Generator().manual_seed(1), dtype=torch.uint8)
    pose = torch.eye(4, dtype=torch.float64)
    phases = ("decode_wall_ms", "fuse_wall_ms", "splat_wall_ms", "score_wall_ms")
    samples: dict[str, list[float]] = {k: [] for k in phases}
    repeats = max(3, args.n // 10)
    closer = EgoFrameCloser(ego="0", grid=grid, fusion=Fusion("zero-shot"), verifier=protocol.Verifier(registry))
    for frame in range(repeats + 1):
        arrived, outcomes = [], []
        for index, (sender, signer) in enumerate(signers.items()):
            g = _random_gaussians(8_000, seed=10 * frame + index + 1, grid=grid)
            packet = protocol.GaussianPacket(sender, "0", frame, frame, frame * 100_000_000, pose.numpy(),
                                             grid.range_min, grid.range_max, g)
            data = protocol.encode(packet, codec="f32", signer=signer)
            arrived.append(ArrivedPacket(sender, frame, data))
            outcomes.append(protocol.LinkOutcome(sender, frame, len(data), "delivered", "", 1.0))
        row = closer.close(frame=frame, timestamp=f"{frame:06d}", t_capture_ns=frame * 100_000_000, ego_pose=pose,
                           own=OwnFrame(own, empty_weight=0.4, radius_sigmas=3.0),
                           arrivals=Arrivals(arrived, outcomes, {}), gt_collab=gt, gt_ego=gt)
        assert row.n_gaussians_fused == 25_600 + 3 * 8_000
        if frame == 0:
            continue  # JIT compilation and first-touch allocations
        for k in phases:
            samples[k].append(getattr(row, k))
    context = {"n_ego": 25_600, "senders": 3, "n_per_sender": 8_000, "codec": "f32", "signed": True,
               "threads": 1, "repeats": repeats, "cores": os.cpu_count()}
    rows = [{"metric": "ego_frame_ms", "phase": k.removesuffix("_wall_ms"), "value": round(statistics.median(v), 3),
             "unit": "ms", **context} for k, v in samples.items()]
    total = [sum(samples[k][i] for k in phases) for i in range(repeats)]
    rows.append({"metric": "ego_frame_ms", "phase": "total", "value": round(statistics.median(total), 3),
                 "unit": "ms", **context})
    return rows


REALTIME_CONFIGS = {  # name -> (encoder, fusion): the default run as users start it, and the LiDAR oracle
    "default": ("auto", "auto"),
    "oracle": ("oracle", "zero-shot"),
}


def realtime_factor(args: argparse.Namespace) -> list[dict]:
    """The default run (the shipped learned encoder and fusion, virtual clock) and the oracle run, --runs
    times each, round robin, without and with the default Rerun recording (``--rerun save``, which reads and
    logs every agent's camera images, as the README's first command does): the median, min and max, and the
    encoder, fusion and checkpoint the runs resolved (from their summaries). ``--ckpt PATH`` adds the
    default run on that checkpoint's learned models (config ``ckpt``)."""
    import tempfile

    from vogs_cp.agents.config import RunConfig
    from vogs_cp.agents.launch.launcher import launch_run
    from vogs_cp.agents.records import read_summary

    configs = {name: (*models, None) for name, models in REALTIME_CONFIGS.items()}
    if args.ckpt:
        configs["ckpt"] = ("auto", "auto", args.ckpt)
    cases = [(name, rerun) for name in configs for rerun in ("none", "save")]
    factors: dict[tuple[str, str], list[float]] = {case: [] for case in cases}
    cpu: dict[tuple[str, str], list[dict[str, float]]] = {case: [] for case in cases}
    ran: dict[tuple[str, str], tuple] = {}
    for _ in range(args.runs):
        for case in cases:
            encoder, fusion, checkpoint = configs[case[0]]
            with tempfile.TemporaryDirectory(prefix="vogs-bench-") as tmp:
                config = RunConfig(frames=args.frames, out=tmp, rerun=case[1], encoder=encoder, fusion=fusion,
                                   checkpoint=checkpoint)
                summary = read_summary(launch_run(config))
            factors[case].append(summary.realtime_factor)
            if summary.cpu_ms_per_frame:
                cpu[case].append(_cpu_by_role(summary.cpu_ms_per_frame, summary.resolved["egos"]))
            ran[case] = (summary.encoder, summary.fusion, summary.vision_only, summary.frames,
                         len(summary.resolved["cavs"]), summary.device, summary.resolved.get("checkpoint"))
    rows = []
    for case in cases:
        encoder, fusion, vision_only, frames, cavs, device, checkpoint = ran[case]
        values = factors[case]
        rows.append({"metric": "realtime_factor" if case[1] == "none" else "realtime_factor_recording",
                     "value": round(statistics.median(values), 4), "statistic": "median", "min": min(values),
                     "max": max(values), "runs": len(values), "unit": "sim_s/wall_s", "config": case[0],
                     "encoder": encoder, "fusion": fusion, "vision_only": vision_only, "checkpoint": checkpoint,
                     "device": device, "frames": frames, "cavs": cavs, "clock": VIRTUAL, "rerun": case[1],
                     "goal": (1.0 if case[1] == "none" else 0.8) if case[0] == "default" else None,
                     "cpu_ms_per_frame": {role: round(statistics.median(c[role] for c in cpu[case]), 1)
                                          for role in ("total", "egos", "senders", "broker")} if cpu[case] else None})
    return rows


def _collaboration(out: Path) -> dict:
    """Of a run's frames.jsonl: frames scored with a packet fused, packets fused of those expected (every
    in-range peer of every frame, a skipped row's peers included), and per-frame collaborative mIoU."""
    from vogs_cp.agents.records import read_rows, read_summary

    rows, summary = read_rows(out), read_summary(out)
    peers = len(summary.resolved["cavs"]) - 1
    with_packets = [r for r in rows if r.status == "scored" and r.fused_entries()]
    expected = sum(peers - sum(e.status == "out_of_range" for e in r.rx) if r.status == "scored" else peers
                   for r in rows)
    fused = sum(len(r.fused_entries()) for r in rows)
    return {"frames": len(rows), "with_collaboration": len(with_packets) / max(1, len(rows)),
            "packets_fused": fused / max(1, expected),
            "miou_by_frame": {r.frame: r.miou for r in rows if r.status == "scored" and r.miou is not None},
            "cpu": _cpu_by_role(summary.cpu_ms_per_frame, summary.resolved["egos"]) if summary.cpu_ms_per_frame
            else None, "skipped": dict(summary.skipped_frames), "realtime_factor": summary.realtime_factor,
            "fallback_share": _fallback_share(summary)}


def _fallback_share(summary) -> dict[str, float] | None:
    """Of the frames of a run: the share each role's agents encoded with the fallback checkpoint (an ego's
    own Gaussians, a sender's sent ones; the mean over the agents of the role); None without a fallback."""
    if summary.fallback_frames is None:
        return None
    egos = summary.resolved["egos"]
    shares = {a: summary.fallback_frames.get(a, 0) / max(1, summary.frames) for a in summary.resolved["cavs"]}
    senders = [v for a, v in shares.items() if a not in egos]
    return {"egos": statistics.mean(shares[a] for a in egos), "senders": statistics.mean(senders) if senders else 0.0}


def _five_cav_scenario() -> Path:
    """A generated 5-CAV town (seed 7, as the default scenario but 5 CAVs), once per user cache."""
    from vogs_cp.scenarios.default import DEFAULT_FRAMES, DEFAULT_IMAGE_SIZE, generate_town

    root = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "vogs-cp" / "bench-5cav-seed7"
    if not (root / "done").exists():
        generate_town(root, seed=7, n_cavs=5, n_frames=DEFAULT_FRAMES, splits={"test": 1},
                      image_size=DEFAULT_IMAGE_SIZE, progress=False)
        (root / "done").write_text("1")
    return root


def realtime_clock(args: argparse.Namespace) -> list[dict]:
    """Round robin, --runs times: the default run under the real-time and the virtual clock, the oracle run
    (virtual clock: the machine's state, as realtime_factor's oracle row) and the 5-CAV town (real-time); the
    real-time runs again with ``--fallback none`` (rows with ``fallback`` null: every frame on the default
    checkpoint, as before the fallback). ``--ckpt`` adds the real-time, virtual and 5-CAV runs on that
    checkpoint's learned models to each round (their rows carry ``checkpoint``), so every set of rows sees the
    same machine state."""
    import tempfile

    from vogs_cp.agents.config import RunConfig
    from vogs_cp.agents.launch.launcher import launch_run
    from vogs_cp.agents.records import read_summary

    five = _five_cav_scenario()
    live = {"realtime": dict(clock=REALTIME), "virtual": dict(clock=VIRTUAL),
            "5cav": dict(clock=REALTIME, data=str(five))}
    variants = {"": {}, "@no-fallback": dict(fallback="none")}  # suffix -> settings of its real-time runs
    if args.ckpt:
        variants["@ckpt"] = dict(checkpoint=args.ckpt)
    cases = {**live, "oracle": dict(clock=VIRTUAL, encoder="oracle", fusion="zero-shot")}
    for suffix, extra in list(variants.items())[1:]:
        cases.update({name + suffix: dict(base, **extra) for name, base in live.items()
                      if base["clock"] == REALTIME or "checkpoint" in extra})
    got: dict[str, list[dict]] = {name: [] for name in cases}
    for _ in range(args.runs):
        for name, extra in cases.items():
            with tempfile.TemporaryDirectory(prefix="vogs-bench-") as tmp:
                out = launch_run(RunConfig(frames=args.frames, out=tmp, rerun="none", **extra))
                got[name].append({**_collaboration(out), "summary": read_summary(out)})
    oracle = [g["summary"].realtime_factor for g in got["oracle"]]
    rows = []
    for suffix in variants:
        own_virtual = "virtual" + suffix in got
        rows += _live_rows({name: got[name + suffix if name + suffix in got else name] for name in live}, args,
                           virtual_row=own_virtual)
    rows.append({"metric": "realtime_factor", "config": "oracle", **_median_row(oracle), "clock": VIRTUAL,
                 "encoder": "oracle", "fusion": "zero-shot", "cpu_ms_per_frame": _median_cpu(got["oracle"]),
                 "note": "the machine's state in this bench run (<= 0.8: its slow state)"})
    return rows


def _median_row(values: list[float]) -> dict:
    return {"value": round(statistics.median(values), 4), "min": round(min(values), 4),
            "max": round(max(values), 4), "runs": len(values), "statistic": "median"}


def _median_cpu(runs: list[dict]) -> dict | None:
    cpu = [g["cpu"] for g in runs if g["cpu"]]
    return {role: round(statistics.median(c[role] for c in cpu), 1) for role in cpu[0]} if cpu else None


def _live_rows(got: dict[str, list[dict]], args: argparse.Namespace, *, virtual_row: bool = True) -> list[dict]:
    """realtime_clock's rows of one set of runs: ``got`` holds its realtime, virtual and 5cav runs (the virtual
    runs' own row only with ``virtual_row``: a set that shares another's virtual runs has none)."""
    first = got["realtime"][0]["summary"]
    context = {"encoder": first.encoder, "fusion": first.fusion, "checkpoint": first.resolved.get("checkpoint"),
               "fallback": first.resolved.get("fallback"), "frames": args.frames, "speed": 1.0,
               "cores": os.cpu_count()}
    gaps = []
    for live, virtual in zip(got["realtime"], got["virtual"]):
        frames = sorted(set(live["miou_by_frame"]) & set(virtual["miou_by_frame"]))
        if frames:
            gaps.append(statistics.mean(virtual["miou_by_frame"][f] for f in frames)
                        - statistics.mean(live["miou_by_frame"][f] for f in frames))
    rows = [
        {"metric": "realtime_frames_with_collaboration",
         **_median_row([g["with_collaboration"] for g in got["realtime"]]), "unit": "fraction", "goal": 0.9,
         "clock": REALTIME, "cpu_ms_per_frame": _median_cpu(got["realtime"]),
         "fallback_share": _median_share(got["realtime"]), **context},
        {"metric": "realtime_packets_fused", **_median_row([g["packets_fused"] for g in got["realtime"]]),
         "unit": "fraction", "goal": 0.8, "clock": REALTIME, **context},
        {"metric": "realtime_miou_gap", **(_median_row(gaps) if gaps else {"value": None}), "unit": "mIoU points",
         "goal": 1.0, "note": "virtual minus real-time mean per-frame collaborative mIoU, frames both scored",
         **context},
        {"metric": "realtime_factor", "config": "default-virtual",
         **_median_row([g["summary"].realtime_factor for g in got["virtual"]]), "clock": VIRTUAL,
         "cpu_ms_per_frame": _median_cpu(got["virtual"]),
         **context, "fallback": got["virtual"][0]["summary"].resolved.get("fallback")},  # none: no deadlines
        {"metric": "realtime_5cav", "cavs": 5, "clock": REALTIME,
         "frames_with_collaboration": _median_row([g["with_collaboration"] for g in got["5cav"]]),
         "packets_fused": _median_row([g["packets_fused"] for g in got["5cav"]]),
         "cpu_ms_per_frame": _median_cpu(got["5cav"]), "skipped_frames": got["5cav"][-1]["skipped"],
         "fallback_share": _median_share(got["5cav"]), **context},
    ]
    return [r for r in rows if virtual_row or r.get("config") != "default-virtual"]


def _median_share(runs: list[dict]) -> dict[str, float] | None:
    """The median over runs of each role's share of frames on the fallback (``_fallback_share``)."""
    shares = [g["fallback_share"] for g in runs if g["fallback_share"] is not None]
    return {role: round(statistics.median(s[role] for s in shares), 3) for role in shares[0]} if shares else None


def _cpu_by_role(per_process: dict[str, float], egos: list[str]) -> dict[str, float]:
    """summary.json's CPU per frame of each process -> the egos', the senders', the broker's and the total."""
    egos_ms = sum(ms for name, ms in per_process.items() if name in egos)
    broker_ms = per_process.get("broker", 0.0)
    total = sum(per_process.values())
    return {"total": total, "egos": egos_ms, "senders": total - egos_ms - broker_ms, "broker": broker_ms}


def agent_frame_ms(args: argparse.Namespace) -> list[dict]:
    """What an agent's frame reads and fits, on the default scenario's first CAV, one thread: parsing a
    frame YAML with PyYAML against the msgpack cache, and the oracle fit's torch reference against
    its compiled backend (medians over the scenario's frames, each run in this process)."""
    import torch

    from vogs_cp.scenarios import load_semantic_points, open_dataset
    from vogs_cp.scenarios.cache import scenario_cache_dir
    from vogs_cp.scenarios.dataset import _parse_yaml, clear_yaml_memory, read_yaml
    from vogs_cp.scenarios.default import default_scenario
    from vogs_cp_core import VoxelGrid
    from vogs_cp_core.oracle import fit_gaussians_to_points

    torch.set_num_threads(1)
    scenario = open_dataset(default_scenario(progress=False)).scenarios[0]
    cav, grid = scenario.cav_ids[0], VoxelGrid()
    paths = [scenario.cav_path(cav) / f"{ts}.yaml" for ts in scenario.timestamps]

    def timed(fn, *fn_args, **fn_kwargs) -> float:
        tic = time.perf_counter()
        fn(*fn_args, **fn_kwargs)
        return (time.perf_counter() - tic) * 1e3

    samples: dict[str, list[float]] = {"yaml_pyyaml": [], "yaml_msgpack_cache": [], "oracle_fit_torch": [],
                                       "oracle_fit_numba": []}
    clouds = [load_semantic_points(scenario, cav, ts) for ts in scenario.timestamps]
    fit = dict(range_min=grid.range_min, range_max=grid.range_max, cell_size=0.15, max_gaussians=25_600)
    fit_gaussians_to_points(torch.from_numpy(clouds[0][0]), torch.from_numpy(clouds[0][1]), **fit)  # compile
    cache_dir = scenario_cache_dir(scenario.path, "yaml")
    for path, (xyz, labels) in zip(paths, clouds):
        samples["yaml_pyyaml"].append(timed(_parse_yaml, path))
        read_yaml(path, cache_dir=cache_dir)  # writes the cache if missing
        clear_yaml_memory()
        samples["yaml_msgpack_cache"].append(timed(read_yaml, path, cache_dir=cache_dir))
        pts, lab = torch.from_numpy(xyz), torch.from_numpy(labels)
        for backend in ("torch", "numba"):
            samples[f"oracle_fit_{backend}"].append(timed(fit_gaussians_to_points, pts, lab, backend=backend, **fit))
    context = {"points": int(statistics.median(len(c[0]) for c in clouds)), "frames": len(paths), "threads": 1,
               "cores": os.cpu_count()}
    rows = [{"metric": "agent_frame_ms", "phase": k, "value": round(statistics.median(v), 3), "unit": "ms", **context}
            for k, v in samples.items()]
    for slow, fast in (("yaml_pyyaml", "yaml_msgpack_cache"), ("oracle_fit_torch", "oracle_fit_numba")):
        rows.append({"metric": "agent_frame_speedup", "phase": fast, "baseline": slow, "unit": "x",
                     "value": round(statistics.median(samples[slow]) / statistics.median(samples[fast]), 2)})
    return rows


CORE_SHARING_S = 1.0  # how long each child times its workload (whole iterations, at least 5)


def _sharing_workload(kind: str) -> Callable[[], object]:
    """One iteration of a core_sharing workload, built once (seeded: every child does the same work)."""
    import torch

    torch.set_num_threads(1)
    if kind == "python":
        return lambda: sum(i * i for i in range(300_000))
    if kind == "conv":
        from vogs_cp_core.backbone import ImageBackbone

        model = ImageBackbone().eval()
        images = torch.rand(4, 3, 144, 192, generator=torch.Generator().manual_seed(0))

        def conv() -> object:
            with torch.no_grad():
                return model(images)

        return conv
    from vogs_cp_core import VoxelGrid
    from vogs_cp_core.splatting import splat

    grid = VoxelGrid()
    g = _random_gaussians(4_800, seed=0, grid=grid)
    return lambda: splat(g, grid, radius_sigmas=3.0, backend="numba")


def _sharing_child(kind: str) -> int:
    """A core_sharing child: warm up, say ready, wait for go on stdin, print its median ms per iteration."""
    work = _sharing_workload(kind)
    for _ in range(3):
        work()
    print("ready", flush=True)
    sys.stdin.readline()
    samples, start = [], time.perf_counter()
    while len(samples) < 5 or time.perf_counter() - start < CORE_SHARING_S:
        tic = time.perf_counter()
        work()
        samples.append((time.perf_counter() - tic) * 1e3)
    print(json.dumps({"ms": statistics.median(samples)}), flush=True)
    return 0


def _sharing_round(kind: str, processes: int) -> float:
    """The median ms per iteration of ``processes`` children run at once (the mean over them)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    children = [subprocess.Popen([sys.executable, __file__, "--sharing-child", kind], stdin=subprocess.PIPE,
                                 stdout=subprocess.PIPE, text=True, env=env) for _ in range(processes)]
    try:
        for child in children:
            if child.stdout.readline().strip() != "ready":
                raise RuntimeError(f"core_sharing: a {kind} child did not start (exit {child.wait()})")
        for child in children:
            child.stdin.write("go\n")
            child.stdin.flush()
        return statistics.mean(json.loads(child.stdout.readline())["ms"] for child in children)
    finally:
        for child in children:
            child.kill()
            child.wait()


def core_sharing(args: argparse.Namespace) -> list[dict]:
    rows = []
    for kind in ("splat", "conv", "python"):
        alone, together = [], []
        for _ in range(args.runs):
            alone.append(_sharing_round(kind, 1))
            together.append(_sharing_round(kind, 2))
        ratios = [2 * a / t for a, t in zip(alone, together)]
        rows.append({"metric": "core_sharing", "workload": kind, "value": round(statistics.median(ratios), 3),
                     "min": round(min(ratios), 3), "max": round(max(ratios), 3), "runs": args.runs,
                     "statistic": "median", "unit": "x one process alone",
                     "ms_alone": round(statistics.median(alone), 2),
                     "ms_two_at_once": round(statistics.median(together), 2),
                     "threads": 1, "cores": os.cpu_count()})
    return rows


MEASUREMENTS: list[Callable[[argparse.Namespace], list[dict]]] = [
    broker_added_latency, broker_packets_per_s, ego_frame_ms, agent_frame_ms, realtime_factor, realtime_clock,
    core_sharing,
]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", help="run only the measurement with this function name")
    parser.add_argument("--n", type=int, default=50, help="packets per scored path (default 50)")
    parser.add_argument("--frames", type=int, default=20, help="frames of the realtime_factor run (default 20)")
    parser.add_argument("--runs", type=int, default=5,
                        help="runs of the realtime_factor, realtime_clock and core_sharing measurements (default 5)")
    parser.add_argument("--ckpt", help="realtime_factor and realtime_clock: also the default runs on this "
                        "checkpoint's learned models (a path, or a name such as fast)")
    parser.add_argument("--sender", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--sharing-child", help=argparse.SUPPRESS)
    parser.add_argument("--endpoint", help=argparse.SUPPRESS)
    parser.add_argument("--mode", default="latency", help=argparse.SUPPRESS)
    parser.add_argument("--bytes", type=int, default=1_000_000, help=argparse.SUPPRESS)
    parser.add_argument("--gap-ms", type=float, default=20.0, help=argparse.SUPPRESS)
    parser.add_argument("--linger-s", type=float, default=2.0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    if args.sender:
        return _sender_main(args)
    if args.sharing_child:
        return _sharing_child(args.sharing_child)
    for measure in MEASUREMENTS:
        if args.only and measure.__name__ != args.only:
            continue
        for row in measure(args):
            print(json.dumps({**row, **MACHINE}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
