"""One vehicle process: replay its CAV, beacon, encode, package and send; as an ego also receive,
fuse, splat, score and log (docs/RUNTIME.md gives the frame protocol)."""

from __future__ import annotations

import json
import logging
import math
import os
import signal
import time
import zlib
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from vogs_cp import protocol
from vogs_cp.agents.allowance import split_budget
from vogs_cp.agents.bus import Bus
from vogs_cp.agents.config import RunConfig
from vogs_cp.agents.ego import ArrivedPacket, EgoFrameCloser
from vogs_cp.agents.encoders import make_encoder
from vogs_cp.agents.fusion import make_fusion
from vogs_cp.agents.plan import resolve_models
from vogs_cp.errors import VogsCpError
from vogs_cp.protocol import keys
from vogs_cp_core import VoxelGrid, cull_to_roi, relative_transform, transform_gaussians

log = logging.getLogger(__name__)

FRAME_PERIOD_NS = 100_000_000  # OPV2V is recorded at 10 Hz
BEACON_WAIT_S = 30.0
FLUSH_WAIT_S = 120.0
TICK_WAIT_S = 600.0


class AgentError(VogsCpError):
    """The agent cannot go on (its scenario, its peers or its link failed)."""


@dataclass(frozen=True)
class AgentPlan:
    """What the launcher decided for one agent of a run."""

    cav: str
    run_id: str
    data_root: str
    scenario: str
    split: str
    n_frames: int
    egos: tuple[str, ...]
    peers: tuple[str, ...]  # every CAV of the run, self included
    keys_dir: str | None  # signing keys: <dir>/<cav>.key and <dir>/registry.json
    t0_wall_ns: int | None = None  # real-time clock: wall time of frame 0
    rerun: str = "none"  # a resolved --rerun spec: save:PATH.rrd, spawn:PORT, serve:PORT, none
    recording_id: str | None = None  # every process of the run logs into this Rerun recording


def noisy_pose(pose: torch.Tensor, *, sigma_m: float, sigma_deg: float, seed: int, cav: str, frame: int) -> torch.Tensor:
    """The pose an agent believes it has: true pose plus Gaussian noise on x, y and yaw (as HEAL)."""
    if sigma_m == 0 and sigma_deg == 0:
        return pose.clone()
    rng = np.random.default_rng([seed, zlib.crc32(cav.encode()), frame])
    dx, dy = rng.normal(0.0, sigma_m, size=2)
    dyaw = math.radians(rng.normal(0.0, sigma_deg))
    c, s = math.cos(dyaw), math.sin(dyaw)
    delta = torch.eye(4, dtype=torch.float64)
    delta[:2, :2] = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    delta[0, 3], delta[1, 3] = dx, dy
    out = pose.double().clone()
    out[:3, :3] = delta[:3, :3] @ out[:3, :3]
    out[:2, 3] += delta[:2, 3]
    return out


class VehicleAgent:
    def __init__(self, config: RunConfig, plan: AgentPlan, bus: Bus) -> None:
        from vogs_cp.scenarios import open_dataset

        self.config, self.plan, self.bus = config, plan, bus
        self.cav = plan.cav
        self.is_ego = plan.cav in plan.egos
        self.grid = VoxelGrid()
        self.scenario = open_dataset(plan.data_root).scenario(plan.scenario, split=plan.split)
        self.timestamps = self.scenario.timestamps[: plan.n_frames]
        encoder_name, fusion_name = resolve_models(config.encoder, config.fusion)
        self.encoder = make_encoder(encoder_name, self.scenario, grid=self.grid, max_gaussians=config.max_gaussians)
        self.signer, self.verifier = self._load_keys()
        self.beacons: dict[tuple[str, int], protocol.PoseBeacon] = {}
        self.departed: set[str] = set()  # peers whose liveliness token vanished: not waited for again
        self.ticks: set[int] = set()
        self.arrived: dict[int, list[ArrivedPacket]] = {}
        self.flushes: dict[int, protocol.Flush] = {}
        self.seq = 0
        self.closed_poses: dict[int, torch.Tensor] = {}  # frames the ego has closed -> its pose then
        self.granted: dict[str, int] = {}  # the allowances of this ego's latest beacon
        self._beaconed: dict[int, torch.Tensor] = {}  # frames whose beacon went out early -> the pose claimed
        # One worker thread encodes (the compiled kernels and torch release the GIL), one frame ahead.
        self._encoder_thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"encode-{plan.cav}")
        self._encoding: dict[int, Future] = {}
        self.last_use: dict[str, tuple[int, int]] = {}  # sender -> (bytes it sent, bytes granted) last frame
        self.stop = False
        self.out = Path(config.out)
        self.rows_path = self.out / "frames.jsonl"
        self.closer = (
            EgoFrameCloser(
                ego=self.cav,
                grid=self.grid,
                fuse=make_fusion(fusion_name),
                deadline_ms=config.deadline_ms,
                latency_compensation=config.latency_compensation,
                verifier=self.verifier,
                comm_range_m=config.comm_range_m,
            )
            if self.is_ego
            else None
        )
        self.viz = self._open_viz()

    def _open_viz(self):
        from vogs_cp.agents.viz import SceneLogger, parse_rerun_spec

        spec = parse_rerun_spec(self.plan.rerun)
        if spec.mode == "none":
            return None
        save_path = None if spec.mode == "save" else self.out / "scene.rrd"
        viz = SceneLogger(spec, recording_id=self.plan.recording_id or self.plan.run_id, process_name=self.cav,
                          save_path=save_path)
        viz.log_static(grid=self.grid, ego=self.cav if self.cav == self.plan.egos[0] else None,
                       camera_names=("camera0", "camera1", "camera2", "camera3"))
        return viz

    # -- set-up -------------------------------------------------------------------------------
    def _load_keys(self):
        if not self.config.sign or self.plan.keys_dir is None:
            return None, None
        keys_dir = Path(self.plan.keys_dir)
        registry = protocol.KeyRegistry.load(keys_dir / "registry.json")
        signer = protocol.Signer.load(self.cav, keys_dir / f"{self.cav}.key")
        verifier = protocol.Verifier(registry) if self.is_ego else None
        return signer, verifier

    def start(self) -> None:
        # Compiled kernels load before the agent says it is alive, so the run's clock leaves them out.
        self.encoder.warm_up()
        if self.closer is not None:
            self.closer.warm_up()
        self.bus.subscribe("beacon")
        if self.config.clock == "virtual":
            self.bus.subscribe("clock")
        if self.is_ego:
            self.bus.subscribe("rx", dst=self.cav)
            self.bus.subscribe("flush", dst=self.cav)
        self.bus.watch_alive()
        self.bus.declare_alive(self.cav)

    # -- events -------------------------------------------------------------------------------
    def _pump(self, timeout_s: float) -> None:
        """Handle one event (or none within the timeout)."""
        event = self.bus.next_event(timeout_s)
        if event is None:
            return
        if event.kind == "alive":
            agent = keys.parse("alive", event.key)["agent"]
            if not event.joined:
                self.departed.add(agent)
            return
        try:
            if event.kind == "rx":
                sender = keys.parse("rx", event.key)["src"]
                header = protocol.peek_header(event.payload)
                latency = None
                if self.config.clock == "realtime" and self.plan.t0_wall_ns is not None:
                    latency = (event.t_arrival_wall_ns - self._wall_of(header.frame)) / 1e6 * self.config.speed
                packet = ArrivedPacket(sender, header.seq, event.payload, latency)
                if header.frame in self.closed_poses:
                    self.closer.hold_late_arrival(frame=header.frame, ego_pose=self.closed_poses[header.frame],
                                                  packet=packet)
                else:
                    self.arrived.setdefault(header.frame, []).append(packet)
                return
            message = protocol.decode(event.payload)
        except protocol.ProtocolError as exc:
            log.warning("dropping a malformed %s message on %s: %s", event.kind, event.key, exc)
            if event.kind == "rx" and self.closer is not None:
                self.closer.reject_reasons[exc.reason] += 1
            return
        if isinstance(message, protocol.PoseBeacon):
            self.beacons[(message.sender, message.frame)] = message
        elif isinstance(message, protocol.Clock):
            self.ticks.add(message.frame)
        elif isinstance(message, protocol.Flush):
            self.flushes[message.frame] = message

    def _wait(self, ready, *, timeout_s: float, what: str, fatal: bool = True) -> bool:
        deadline = time.monotonic() + timeout_s
        while not ready():
            if self.stop:
                raise AgentError("stopped")
            left = deadline - time.monotonic()
            if left <= 0:
                if fatal:
                    raise AgentError(f"agent {self.cav}: no {what} within {timeout_s:.0f} s")
                return False
            self._pump(min(left, 0.5))
        return True

    def _wall_of(self, frame: int) -> int:
        return int(self.plan.t0_wall_ns + frame * FRAME_PERIOD_NS / self.config.speed)

    # -- one frame ----------------------------------------------------------------------------
    def run(self) -> int:
        self.start()
        self.out.mkdir(parents=True, exist_ok=True)
        for index, timestamp in enumerate(self.timestamps):
            if self.config.clock == "virtual":
                self._wait(lambda i=index: i in self.ticks, timeout_s=TICK_WAIT_S, what=f"clock tick {index}")
            else:
                while (delay := (self._wall_of(index) - time.time_ns()) / 1e9) > 0:
                    self._pump(min(delay, 0.05))
            self.frame(index, timestamp)
        if self.closer is not None:
            self._write_summary()
        if self.viz is not None:
            self.viz.close()
        return 0

    def frame(self, index: int, timestamp: str) -> None:
        from vogs_cp.scenarios import load_lidar_pose

        t_capture_ns = index * FRAME_PERIOD_NS
        pose = self._beaconed.pop(index, None)
        if pose is None:
            pose = self._send_beacon(index, load_lidar_pose(self.scenario, self.cav, timestamp))
        self._encode_ahead(index)
        frame, encoded, encode_ms, own_sums = self._encoding.pop(index).result()
        if self.viz is not None:
            self.viz.log_agent(self.cav, frame=index, t_sim_ns=t_capture_ns, pose=pose, roi_min=self.grid.range_min,
                               roi_max=self.grid.range_max,
                               cameras=[(c.name, c.image, c.intrinsic, c.camera_to_lidar) for c in frame.cameras
                                        if c.image is not None])

        receivers = [e for e in self.plan.egos if e != self.cav]
        self._wait(lambda: all((r, index) in self.beacons or r in self.departed for r in receivers),
                   timeout_s=BEACON_WAIT_S, what=f"beacons of frame {index}", fatal=False)
        counters: dict[str, float] = {"encode_wall_ms": encode_ms, "n_gaussians": len(encoded.gaussians)}
        for receiver in sorted(receivers):
            beacon_r = self.beacons.get((receiver, index))
            if beacon_r is None:
                continue
            n_bytes = self._send(index, t_capture_ns, pose, encoded.gaussians, beacon_r)
            if n_bytes is not None:
                counters[f"bytes_to/{receiver}"] = n_bytes
        self.bus.put("stats", protocol.encode(protocol.Stats(self.cav, index, "sender", counters)), agent=self.cav)

        if self.closer is None:
            self._encode_next_ahead(index)
        else:
            self._close_ego_frame(index, timestamp, t_capture_ns, pose, encoded, encode_ms, own_sums)
        self._forget(index)

    # -- encoding one frame ahead ----------------------------------------------------------------
    def _load_and_encode(self, index: int):
        from vogs_cp.scenarios import load_frame

        frame = load_frame(self.scenario, self.cav, self.timestamps[index], image_size=self.encoder.image_size,
                           images=self.encoder.needs_images or self.viz is not None)
        tic = time.perf_counter()
        encoded = self.encoder.encode(frame)
        encode_ms = (time.perf_counter() - tic) * 1e3
        own_sums = None
        if self.closer is not None:  # an ego's own splat does not wait for what arrives
            tic = time.perf_counter()
            own_sums = (self.closer.sums(encoded.gaussians, encoded.radius_sigmas),
                        (time.perf_counter() - tic) * 1e3)
        return frame, encoded, encode_ms, own_sums

    def _encode_ahead(self, index: int) -> None:
        if index not in self._encoding:
            self._encoding[index] = self._encoder_thread.submit(self._load_and_encode, index)

    def _encode_next_ahead(self, index: int) -> None:
        """Start encoding frame index + 1 on the encoder thread once its capture time has come (its
        tick, or its wall time): it then overlaps this process's packaging or splatting of frame
        `index`. One worker encodes the frames in order, so an encoder's state (the oracle's cell)
        evolves as it would inline."""
        if self._has_begun(index + 1):
            self._encode_ahead(index + 1)

    def _has_begun(self, index: int) -> bool:
        """Whether frame `index` has been captured: its tick is here (virtual clock), or its wall time."""
        if index >= len(self.timestamps):
            return False
        if self.config.clock == "virtual":
            return index in self.ticks
        return time.time_ns() >= self._wall_of(index)

    def _send_beacon(self, index: int, true_pose: torch.Tensor) -> torch.Tensor:
        """Publish this agent's frame-`index` beacon (an ego's carries the allowances) -> the pose it claims."""
        sigma_m, sigma_deg = self.config.pose_noise
        pose = noisy_pose(true_pose, sigma_m=sigma_m, sigma_deg=sigma_deg, seed=self.config.seed, cav=self.cav,
                          frame=index)
        others = [p for p in self.plan.peers if p != self.cav and p not in self.departed]
        allowance = {}
        if self.is_ego and self.config.budget is not None and others:
            allowance = split_budget(self.config.budget, others, self.last_use)
        self.granted = allowance
        beacon = protocol.PoseBeacon(self.cav, index, index * FRAME_PERIOD_NS, pose.numpy(), self.grid.range_min,
                                     self.grid.range_max, allowance)
        self.bus.put("beacon", protocol.encode(beacon), agent=self.cav)
        return pose

    def _beacon_next_early(self, index: int) -> None:
        """An ego that holds the flush of frame `index` knows all that its frame-(index + 1) beacon
        depends on (its pose, and for allowances what each sender used in frame `index`): publishing
        it now, before the splat and score of frame `index`, lets the senders package frame index + 1
        meanwhile. The beacon's content is what it would be later, so runs stay deterministic."""
        from vogs_cp.scenarios import load_lidar_pose

        nxt = index + 1
        if nxt in self._beaconed or not self._has_begun(nxt):
            return
        self._beaconed[nxt] = self._send_beacon(nxt, load_lidar_pose(self.scenario, self.cav, self.timestamps[nxt]))

    def _send(self, index, t_capture_ns, pose, gaussians, beacon_r) -> int | None:
        receiver_pose = torch.tensor(np.array(beacon_r.pose), dtype=torch.float64)
        if float(torch.linalg.norm(receiver_pose[:2, 3] - pose[:2, 3])) > self.config.comm_range_m:
            return None
        moved = transform_gaussians(gaussians, relative_transform(pose, receiver_pose))
        culled, _ = cull_to_roi(moved, beacon_r.roi_min, beacon_r.roi_max)
        n_in_roi = len(culled)
        allowance = beacon_r.allowance_bytes.get(self.cav)
        packet_fields = dict(sender=self.cav, receiver=beacon_r.sender, frame=index, seq=self.seq,
                             t_capture_ns=t_capture_ns, sender_pose=pose.numpy(),
                             roi_min=tuple(beacon_r.roi_min), roi_max=tuple(beacon_r.roi_max))
        if allowance is not None:
            culled, _ = protocol.select_for_budget(
                culled, int(allowance), self.config.codec, self.config.selection,
                packet=packet_fields, signed=self.signer is not None, seed=self.config.seed + index,
            )
        data = protocol.encode(protocol.GaussianPacket(gaussians=culled, **packet_fields),
                               codec=self.config.codec, signer=self.signer)
        self.bus.put("tx", data, src=self.cav, dst=beacon_r.sender)
        _append_line(self.out / "tx.jsonl", {"sender": self.cav, "receiver": beacon_r.sender, "frame": index,
                                              "seq": self.seq, "bytes": len(data), "n_gaussians": len(culled),
                                              "n_gaussians_in_roi": n_in_roi, "codec": self.config.codec})
        self.seq += 1
        return len(data)

    def _close_ego_frame(self, index, timestamp, t_capture_ns, pose, encoded, encode_ms, own_sums) -> None:
        from vogs_cp.scenarios import collaborative_gt, ego_gt

        if self.config.clock == "virtual":
            self._wait(lambda: index in self.flushes, timeout_s=FLUSH_WAIT_S, what=f"flush of frame {index}")
        else:
            deadline_ns = self._wall_of(index) + int(self.config.deadline_ms * 1e6 / self.config.speed)
            while index not in self.flushes and (left := (deadline_ns - time.time_ns()) / 1e9) > 0:
                self._pump(min(left, 0.02))
            # What is already in the inbox was received (its latency counts from its arrival stamp),
            # even when this process runs behind the wall clock.
            while not self.bus.inbox.empty():
                self._pump(0.0)
        flush = self.flushes.get(index)
        if flush is not None:
            # Packets the broker delivered before its flush: in order on one link, but never fatal to wait.
            wanted = {(o.sender, o.seq) for o in flush.outcomes if o.status == "delivered"}
            self._wait(lambda: wanted <= {(p.sender, p.seq) for p in self.arrived.get(index, [])},
                       timeout_s=2.0, what=f"delivered packets of frame {index}", fatal=False)
            # What each sender used of its allowance: the packets delivered and received (fused, late or
            # rejected alike), known before decoding.
            got = {(p.sender, p.seq): len(p.data) for p in self.arrived.get(index, [])}
            self.last_use = {o.sender: (got[(o.sender, o.seq)], self.granted[o.sender]) for o in flush.outcomes
                             if o.status == "delivered" and (o.sender, o.seq) in got and o.sender in self.granted}
            self._beacon_next_early(index)
            self._encode_next_ahead(index)
        peer_poses = {
            sender: torch.tensor(np.array(b.pose), dtype=torch.float64)
            for (sender, f), b in self.beacons.items()
            if f == index and sender != self.cav
        }
        row = self.closer.close(
            frame=index,
            t_capture_ns=t_capture_ns,
            ego_pose=pose,
            own=encoded.gaussians,
            empty_weight=encoded.empty_weight,
            radius_sigmas=encoded.radius_sigmas,
            arrived=self.arrived.get(index, []),
            outcomes=list(flush.outcomes) if flush is not None else None,
            peer_poses=peer_poses,
            gt_collab=collaborative_gt(self.scenario, self.cav, timestamp, self.grid, range_m=self.config.comm_range_m),
            gt_ego=ego_gt(self.scenario, self.cav, timestamp, self.grid),
            own_sums=own_sums[0],
        )
        if flush is None:  # real-time clock, closed at the deadline: what arrived is what was used
            self.last_use = {e["sender"]: (e["bytes"], self.granted[e["sender"]]) for e in row["rx"]
                             if e["sender"] in self.granted and e["status"] in ("fused", "late", "rejected")
                             and "from_frame" not in e}
        self.closed_poses = {index: pose}
        row["timestamp"] = timestamp
        row["encode_wall_ms"] = round(encode_ms, 3)
        row["own_splat_wall_ms"] = round(own_sums[1], 3)  # on the encoder thread, beside the frame before
        if self.viz is not None:
            self._log_ego_frame(index, t_capture_ns, row)
        _append_line(self.rows_path, row)
        counters = {"rx_bytes": row["rx_bytes"], "n_gaussians_fused": row["n_gaussians_fused"]}
        self.bus.put("stats", protocol.encode(protocol.Stats(self.cav, index, "ego", counters)), agent=self.cav)

    def _log_ego_frame(self, index: int, t_capture_ns: int, row: dict) -> None:
        from vogs_cp.scenarios import collaborative_gt

        at = dict(frame=index, t_sim_ns=t_capture_ns)
        for sender, gaussians in self.closer.last_received.items():
            self.viz.log_gaussians(f"world/{self.cav}/received/{sender}", gaussians, **at)
        if self.closer.last_fused is not None:
            self.viz.log_gaussians(f"world/{self.cav}/fused", self.closer.last_fused, **at)
        gt = collaborative_gt(self.scenario, self.cav, self.timestamps[index], self.grid,
                              range_m=self.config.comm_range_m)
        self.viz.log_occupancy(self.cav, pred_labels=self.closer.last_labels, gt_labels=gt, grid=self.grid, **at)
        fused = [e for e in row["rx"] if e["status"] == "fused" and "from_frame" not in e]
        self.viz.log_metrics(
            self.cav,
            bytes_by_sender={e["sender"]: e["bytes"] for e in row["rx"] if e["sender"] != self.cav},
            latency_ms_by_sender={e["sender"]: e["latency_ms"] for e in fused},
            iou=row["iou"], miou=row["miou"], **at,
        )

    def _forget(self, index: int) -> None:
        for key in [k for k in self.beacons if k[1] < index]:
            del self.beacons[key]
        for store in (self.arrived, self.flushes):
            for frame in [f for f in store if f < index]:
                del store[frame]

    def _write_summary(self) -> None:
        summary = self.closer.summary()
        summary["ego"] = self.cav
        summary["metric_state"] = {
            "collab": self.closer.collab.state_dict(),
            "single": self.closer.single.state_dict(),
        }
        path = self.out / "egos" / f"{self.cav}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(summary, indent=2, sort_keys=True))


def _append_line(path: Path, record: dict) -> None:
    """Append one JSON line with a single write, so lines of several processes never interleave."""
    line = (json.dumps(record, sort_keys=True) + "\n").encode()
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, line)
    finally:
        os.close(fd)


def run_agent(config: RunConfig, plan: AgentPlan, zenoh_config) -> int:
    bus = Bus(zenoh_config, run=plan.run_id)
    agent = None

    def on_signal(signum, _frame):
        if agent is not None:
            agent.stop = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        agent = VehicleAgent(config, plan, bus)
        return agent.run()
    except AgentError as exc:
        if agent is not None and agent.stop:
            return 0
        raise exc
    finally:
        if agent is not None:
            agent._encoder_thread.shutdown(wait=True, cancel_futures=True)
            if agent.viz is not None:
                agent.viz.close()
        bus.close()
