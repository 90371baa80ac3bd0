"""One vehicle process: replay its CAV, beacon, encode, package and send; as an ego also receive,
fuse, splat, score and log (docs/RUNTIME.md gives the frame protocol).

The parts: ``Inbox`` (what arrived), ``FramePacer`` (when frames happen), ``EncodeAhead`` (encoding
on a worker thread), ``Sender`` (beacon and packets), ``AllowanceBook`` and ``EgoFrameCloser`` (the
ego's frame). ``VehicleAgent`` only waits for events and passes them between those parts and Zenoh.
"""

from __future__ import annotations

import logging
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import torch

from vogs_cp import protocol
from vogs_cp.agents.checkpoints import resolve_device, resolve_models
from vogs_cp.agents.config import RunConfig
from vogs_cp.agents.records import (
    FRAMES_FILE,
    TX_FILE,
    FrameRow,
    PacketStatus,
    TxRecord,
    append_line,
    write_ego_part,
)
from vogs_cp.agents.runtime.allowance import AllowanceBook
from vogs_cp.agents.runtime.ego import Arrivals, EgoFrameCloser, OwnFrame
from vogs_cp.agents.runtime.encoding import EncodeAhead, PendingFrame
from vogs_cp.agents.runtime.inbox import Inbox
from vogs_cp.agents.runtime.models import make_encoder, make_fusion
from vogs_cp.agents.runtime.pacing import VIRTUAL, FramePacer
from vogs_cp.agents.runtime.scene import open_scene_logger
from vogs_cp.agents.runtime.sender import Sender, beacon_pose
from vogs_cp.agents.runtime.session import Bus
from vogs_cp.agents.runtime.stall import StallWatch, report_stall
from vogs_cp.broker.zenoh_config import ZenohConfigError, wait_until_listening
from vogs_cp.errors import VogsCpError
from vogs_cp_core import VoxelGrid

log = logging.getLogger(__name__)

INBOX_AHEAD = {"virtual": 4, "realtime": 10}  # frames past the one in work an agent accepts messages of
BEACON_WAIT_S = 30.0
FLUSH_WAIT_S = 120.0
TICK_WAIT_S = 600.0
DELIVERED_WAIT_S = 2.0  # packets the broker delivered before its flush: in order on one link, never fatal
ROUTER_WAIT_S = 120.0  # for the router of --connect to listen
LAST_FLUSH_WAIT_S = 10.0  # how long a sender waits, after its last frame, for the broker to close it


class AgentError(VogsCpError):
    """The agent cannot go on (its scenario, its peers or its link failed)."""


@dataclass(frozen=True)
class AgentSetup:
    """What the launcher decided for one agent of a run."""

    cav: str
    run_id: str
    data_root: str
    scenario: str
    split: str
    n_frames: int
    egos: tuple[str, ...]
    peers: tuple[str, ...]  # every CAV of the run, self included
    registry: str | None  # the run's public key registry (None: no signatures, --no-sign)
    credentials: protocol.Credentials | None  # this agent's key and the run's Zenoh login
    t0_wall_ns: int | None = None  # real-time clock: wall time of frame 0
    rerun: str = "none"  # a resolved --rerun spec: save:PATH.rrd, spawn:PORT, serve:PORT, none
    recording_id: str | None = None  # every process of the run logs into this Rerun recording
    rejoin: bool = False  # a restarted agent: it takes up the run from the next frame instead of frame 0


def load_keys(config: RunConfig, setup: AgentSetup) -> tuple[protocol.Signer | None, protocol.Verifier | None]:
    """This agent's signer and the verifier of the run's key registry (every message it takes is checked)."""
    if not config.sign or setup.registry is None or setup.credentials is None:
        return None, None
    if setup.credentials.identity != setup.cav:
        raise AgentError(f"agent {setup.cav}: the credentials given are {setup.credentials.identity}'s")
    return setup.credentials.signer, protocol.Verifier(protocol.KeyRegistry.load(setup.registry))


class VehicleAgent:
    def __init__(self, config: RunConfig, setup: AgentSetup, bus: Bus) -> None:
        from vogs_cp.scenarios import open_dataset

        if config.clock != VIRTUAL and setup.t0_wall_ns is None:
            raise AgentError(f"agent {setup.cav}: --clock {config.clock} needs --t0-wall-ns (frame 0's wall time)")
        self.config, self.setup, self.bus, self.cav = config, setup, bus, setup.cav
        self.out = Path(config.out)
        self.grid = VoxelGrid()
        self.scenario = open_dataset(setup.data_root).scenario(setup.scenario, split=setup.split)
        self.timestamps = self.scenario.timestamps[: setup.n_frames]
        self.pacer = FramePacer(config.clock, len(self.timestamps), config.speed, setup.t0_wall_ns)
        signer, verifier = load_keys(config, setup)
        self.inbox = Inbox(latency_ms=self.pacer.latency_ms, me=self.cav, verifier=verifier,
                           ahead=INBOX_AHEAD[config.clock])
        self.signer = signer
        encoder_name, fusion_name = resolve_models(config.encoder, config.fusion, config.checkpoint)
        device = resolve_device(config.device)
        self.encoder = make_encoder(encoder_name, self.scenario, grid=self.grid, max_gaussians=config.max_gaussians,
                                    device=device, checkpoint=config.checkpoint)
        self.sender = Sender(self.cav, self.grid, config.codec, config.selection, config.seed, config.comm_range_m,
                             config.pose_noise, signer, receiver_view=self._receiver_view(),
                             codec_options=dict(protocol.PRECISIONS[config.precision]))
        is_ego = self.cav in setup.egos
        self.allowances = AllowanceBook(config.budget if is_ego else None)
        fusion = make_fusion(fusion_name, device=device, checkpoint=config.checkpoint) if is_ego else None
        self.closer = EgoFrameCloser(self.cav, self.grid, fusion, self.encoder.name, config.deadline_ms,
                                     config.latency_compensation, config.comm_range_m) if is_ego else None
        self.viz = open_scene_logger(setup.rerun, recording_id=setup.recording_id or setup.run_id,
                                     process_name=self.cav, out=self.out, grid=self.grid,
                                     ego=self.cav if self.cav == setup.egos[0] else None)
        # A sender refines only the anchors its receivers' ROIs can get (agents/runtime/encoding.py).
        staged = self.closer is None and getattr(self.encoder, "staged", False)
        self.anchors = self.encoder.anchors() if staged else None
        self.encoding = EncodeAhead(load=self._load_frame, encoder=self.encoder,
                                    sums=self.closer.sums if self.closer else None, name=self.cav, staged=staged)
        self.beaconed: dict[int, torch.Tensor] = {}  # frames whose beacon went out early -> the pose claimed
        self.closed_pose: torch.Tensor | None = None  # the ego's pose in its last closed frame
        self.current = -1  # the frame in work
        self.skipped: set[int] = set()  # real-time clock: frames this agent skipped (announced)
        self.skipped_rows: list[FrameRow] = []  # an ego's rows of skipped frames, written in frame order
        self.sent_packets, self.sent_bytes = 0, 0
        self.stop = False

    def _receiver_view(self) -> protocol.ReceiverView | None:
        """What a receiver's cameras see (selections lacks, lacks-rare): the dataset's mounting, read off this CAV's
        first frame."""
        if self.config.selection not in protocol.VIEW_POLICIES:
            return None
        from vogs_cp.scenarios import load_frame

        return protocol.camera_view(load_frame(self.scenario, self.cav, self.timestamps[0], images=False).cameras)

    def _load_frame(self, index: int):
        from vogs_cp.scenarios import load_frame

        return load_frame(self.scenario, self.cav, self.timestamps[index], image_size=self.encoder.image_size,
                          images=self.encoder.needs_images or self.viz is not None)

    # -- events -------------------------------------------------------------------------------
    def start(self) -> None:
        # Compiled kernels load before the agent says it is alive, so the run's clock leaves them out.
        self.encoder.warm_up()
        self.sender.warm_up()
        if self.closer is not None:
            self.closer.warm_up()
        self.bus.subscribe("beacon")
        if self.config.clock == VIRTUAL:
            self.bus.subscribe("clock")
        self.bus.subscribe("flush", dst=self.cav)  # a sender's: the broker has all it sent of a frame
        if self.closer is not None:
            self.bus.subscribe("rx", dst=self.cav)
            self.bus.subscribe("stats")  # a sender's Stats says when it skipped a frame
        self.bus.watch_alive()
        self.bus.declare_alive(self.cav)

    def _pump(self, timeout_s: float) -> None:
        """Handle one event (or none within the timeout)."""
        event = self.bus.next_event(timeout_s)
        if self.config.clock != VIRTUAL:
            self._announce_skips()
        if event is None:
            return
        self.inbox.add(event)
        for frame, packet in self.inbox.take_late():
            self.closer.hold_late_arrival(frame=frame, ego_pose=self.closed_pose, packet=packet)

    def _drain(self) -> None:
        """Handle every event already received."""
        while self.bus.has_events():
            self._pump(0.0)

    def _wait(self, ready: Callable[[], bool], *, timeout_s: float, what: str, fatal: bool = True) -> bool:
        deadline, watch = time.monotonic() + timeout_s, StallWatch(what)
        while not ready():
            if self.stop:
                raise AgentError("stopped")
            if protocol.LAUNCHER_ID in self.inbox.departed:
                raise AgentError(f"agent {self.cav}: the launcher left the run (it ended or died) while this agent "
                                 f"waited for {what}")
            left = deadline - time.monotonic()
            if left <= 0:
                if fatal:
                    raise AgentError(f"agent {self.cav}: no {what} within {timeout_s:.0f} s")
                return False
            if (waited := watch.check()) is not None:
                report_stall(log, f"agent {self.cav}", watch, waited)
            self._pump(min(left, 0.5))
        return True

    def _has_begun(self, index: int) -> bool:
        return self.pacer.has_begun(index, ticks=self.inbox.ticks, now_wall_ns=time.time_ns())

    # -- one frame ----------------------------------------------------------------------------
    def run(self) -> int:
        self.start()
        self.out.mkdir(parents=True, exist_ok=True)
        role = "ego" if self.closer is not None else "sender"
        log.info("agent %s (%s) of run %s: %d frames of %s, %s clock; encoder %s%s, fusion %s; peers %s; egos %s",
                 self.cav, role, self.setup.run_id, len(self.timestamps), self.setup.scenario, self.config.clock,
                 self.encoder.name, f" on {self.encoder.device}" if hasattr(self.encoder, "device") else "",
                 self.closer.fusion.variant if self.closer else "-", ", ".join(self.setup.peers),
                 ", ".join(self.setup.egos))
        index = self._first_frame()
        while index < len(self.timestamps):
            if self.config.clock == VIRTUAL:
                self._wait(lambda i=index: i in self.inbox.ticks, timeout_s=TICK_WAIT_S, what=f"clock tick {index}")
            elif (index := self._catch_up(index)) >= len(self.timestamps):
                break
            self.frame(index, self.timestamps[index])
            index += 1
        if self.closer is None:
            self._await_last_flush(len(self.timestamps) - 1)
        else:
            write_ego_part(self.out, self.closer.part())
        log.info("agent %s done: %d frames worked on, %d skipped; %d packets sent, %d bytes", self.cav,
                 len(self.timestamps) - len(self.skipped), len(self.skipped), self.sent_packets, self.sent_bytes)
        if self.viz is not None:
            self.viz.close()
        return 0

    def _await_last_flush(self, last: int) -> None:
        """A sender leaves once the broker has closed its last frame (the flush the broker sends every agent
        that beaconed): a Zenoh session closed while its last packet and Stats still wait in its queue to a
        loaded router loses them (seen under a flood of forgeries: the ego's last row lacked the packet)."""
        if not self._wait(lambda: last in self.inbox.flushes, timeout_s=LAST_FLUSH_WAIT_S,
                          what=f"the broker's flush of frame {last}", fatal=False):
            log.warning("agent %s: no flush of its last frame %d from the broker within %.0f s; leaving anyway",
                        self.cav, last, LAST_FLUSH_WAIT_S)

    def _first_frame(self) -> int:
        """0, or for a rejoining agent the next frame the run gets to: the first tick it hears (virtual
        clock; the ticks before it joined are gone) or the next capture (real-time clock). The frames it
        missed are absences, which the egos' rows show (missing, departed), not skips."""
        if not self.setup.rejoin:
            return 0
        if self.config.clock == VIRTUAL:
            self.inbox.behind = self.inbox.ahead = len(self.timestamps)  # any tick of the run, until the first
            self._wait(lambda: bool(self.inbox.ticks), timeout_s=TICK_WAIT_S, what="a clock tick to rejoin at")
            first = min(self.inbox.ticks)
            self.inbox.behind, self.inbox.ahead = Inbox.behind, INBOX_AHEAD[VIRTUAL]
        else:
            first = self.pacer.newest_captured(time.time_ns()) + 1
        self.inbox.current = first - 1
        self._put_stats(first, "rejoin", {})  # the broker waits for this agent from this frame on
        log.info("agent %s rejoins the run at frame %d", self.cav, first)
        return first

    def _catch_up(self, index: int) -> int:
        """Real-time clock: the next frame to work on. Frames captured while the last one was in work are
        skipped up to the newest captured one (a car never queues behind the wall clock); otherwise wait
        for frame ``index``'s capture."""
        while index in self.skipped:
            index += 1
        if index >= len(self.timestamps):
            return index
        while (delay := (self.pacer.wall_ns(index) - time.time_ns()) / 1e9) > 0:
            self._pump(min(delay, 0.05))
        newest = self.pacer.newest_captured(time.time_ns())
        for frame in range(index, newest):
            self._skip(frame)
        self._write_skipped_rows()
        return max(index, newest)

    def _announce_skips(self) -> None:
        """Real-time clock, while frame ``current`` is in work: a frame with a newer one already captured is
        skipped for sure, so say so at once (the broker and the egos then need not wait for it)."""
        newest = self.pacer.newest_captured(time.time_ns())
        for frame in range(self.current + 1, newest):
            if frame not in self.skipped:
                self._skip(frame)

    def _skip(self, index: int) -> None:
        """Record and announce a frame this agent does not work on: the broker and the egos must not wait
        for it, and its rows say why."""
        log.info("agent %s skips frame %d: frame %d was in work when it was captured", self.cav, index, self.current)
        self.skipped.add(index)
        self.encoding.discard([index])
        lag_ms = (time.time_ns() - self.pacer.wall_ns(index)) / 1e6
        reason = "behind: the previous frame was still in work when this one was captured"
        for receiver in sorted(e for e in self.setup.egos if e != self.cav):
            append_line(self.out / TX_FILE, TxRecord(self.cav, receiver, index, None, 0, 0, 0, self.config.codec,
                                                     status="skipped", start_lag_wall_ms=round(lag_ms, 3),
                                                     reason=reason))
        self._put_stats(index, "sender", {"skipped": 1.0})
        if self.closer is not None:
            row = FrameRow.skipped(frame=index, t_capture_ns=self.pacer.t_capture_ns(index), ego=self.cav,
                                   timestamp=self.timestamps[index], reason=reason, encoder=self.encoder.name,
                                   fusion=self.closer.fusion.variant, vision_only=self.encoder.vision_only,
                                   start_lag_wall_ms=round(lag_ms, 3))
            self.skipped_rows.append(row)
            self._put_stats(index, "ego", {"skipped": 1.0})

    def _write_skipped_rows(self) -> None:
        """The rows of frames skipped while an earlier one was in work go after that one's row."""
        for row in sorted(self.skipped_rows, key=lambda r: r.frame):
            self.closer.rows.append(row)
            append_line(self.out / FRAMES_FILE, row)
        self.skipped_rows.clear()

    def _start_lag_ms(self, index: int) -> float:
        """Real-time clock: how long after its capture this agent started frame ``index`` (0 under the virtual clock)."""
        return 0.0 if self.config.clock == VIRTUAL else (time.time_ns() - self.pacer.wall_ns(index)) / 1e6

    def frame(self, index: int, timestamp: str) -> None:
        self.current = self.inbox.current = index
        start_lag_ms = self._start_lag_ms(index)
        pose = self.beaconed.pop(index, None)
        if pose is None:
            pose = self._send_beacon(index)
        watch = StallWatch(f"its own encoding of frame {index}")
        while not self.encoding.wait(index, timeout_s=0.01):  # events keep coming in meanwhile
            if self.stop:
                raise AgentError("stopped")
            if (waited := watch.check()) is not None:
                report_stall(log, f"agent {self.cav}", watch, waited)
            self._drain()
            if self.config.clock != VIRTUAL:
                self._announce_skips()
        cav_frame, own = self.encoding.result(index)
        if self.viz is not None:
            self.viz.log_agent(self.cav, frame=index, t_sim_ns=self.pacer.t_capture_ns(index), pose=pose,
                               roi_min=self.grid.range_min, roi_max=self.grid.range_max,
                               cameras=[(c.name, c.image, c.intrinsic, c.camera_to_lidar) for c in cav_frame.cameras
                                        if c.image is not None])
        self._send_packets(index, pose, own, start_lag_ms)
        if self.closer is None:
            self._encode_next_ahead(index)
        else:
            self._close_ego_frame(index, timestamp, pose, own, start_lag_ms)
        self.inbox.forget_before(index)

    def _send_beacon(self, index: int) -> torch.Tensor:
        """Publish this agent's frame-``index`` beacon (an ego's carries the allowances) -> the pose it claims."""
        from vogs_cp.scenarios import load_lidar_pose

        peers = [p for p in self.setup.peers if p != self.cav and p not in self.inbox.departed]
        true_pose = load_lidar_pose(self.scenario, self.cav, self.timestamps[index])
        beacon = self.sender.beacon(index, true_pose, self.allowances.grant(peers))
        self.bus.put("beacon", protocol.encode(beacon, signer=self.signer), agent=self.cav)
        return beacon_pose(beacon)

    def _send_packets(self, index: int, pose: torch.Tensor, own: OwnFrame | PendingFrame, start_lag_ms: float) -> None:
        """One packet per ego in range, once their beacons are here; then "sent everything" to the broker.
        Under the real-time clock a beacon is waited for until the frame's deadline only: an ego that
        skipped the frame sends none. A staged frame is refined then, for the anchors those egos need."""
        receivers = sorted(e for e in self.setup.egos if e != self.cav)
        wait_s = BEACON_WAIT_S
        if self.config.clock != VIRTUAL:
            wait_s = max(0.0, (self.pacer.deadline_wall_ns(index, self.config.deadline_ms) - time.time_ns()) / 1e9)
        self._wait(lambda: self.inbox.has_beacons(receivers, index), timeout_s=wait_s,
                   what=f"beacons of frame {index}", fatal=False)
        if isinstance(own, PendingFrame):
            beacons = [b for r in receivers if (b := self.inbox.beacons.get((r, index))) is not None]
            own = self.encoding.finish(own, self.sender.needed_anchors(pose, beacons, *self.anchors))
        # n_gaussians: those this vehicle made this frame (a staged sender's: of the anchors refined)
        counters: dict[str, float] = {"encode_wall_ms": own.encode_wall_ms, "n_gaussians": len(own.gaussians)}
        for receiver in receivers:
            beacon = self.inbox.beacons.get((receiver, index))
            outgoing = None if beacon is None else self.sender.package(index, pose, own.gaussians, beacon)
            if outgoing is None:
                continue
            self.bus.put("tx", outgoing.data, src=self.cav, dst=outgoing.receiver)
            append_line(self.out / TX_FILE, replace(outgoing.record, start_lag_wall_ms=round(start_lag_ms, 3)))
            counters[f"bytes_to/{receiver}"] = outgoing.record.bytes
            self.sent_packets += 1
            self.sent_bytes += outgoing.record.bytes
        self._put_stats(index, "sender", counters)

    def _put_stats(self, frame: int, role: str, counters: dict[str, float]) -> None:
        """Signed Stats; a sender's also carry what the inbox has dropped so far ("dropped/<kind>/<reason>")."""
        if role == "sender":
            counters = {**counters, **{f"dropped/{k}": float(v) for k, v in self.inbox.dropped.items()}}
        stats = protocol.Stats(self.cav, frame, role, counters)
        self.bus.put("stats", protocol.encode(stats, signer=self.signer), agent=self.cav)

    def _encode_next_ahead(self, index: int) -> None:
        """Start encoding frame index + 1 once its capture time has come (its tick, or its wall time)."""
        if self._has_begun(index + 1):
            self.encoding.start(index + 1)

    def _beacon_next_early(self, index: int) -> None:
        """An ego that holds the flush of frame ``index`` knows all that its frame-(index + 1) beacon
        depends on (its pose, and for allowances what each sender used in frame ``index``): publishing
        it now, before the splat and score of frame ``index``, lets the senders package frame index + 1
        meanwhile. The beacon's content is what it would be later, so runs stay deterministic."""
        nxt = index + 1
        if nxt not in self.beaconed and self._has_begun(nxt):
            try:
                self.beaconed[nxt] = self._send_beacon(nxt)
            except VogsCpError as exc:  # a broken file of frame index + 1 must not cost frame index its row
                log.warning("agent %s: no early beacon of frame %d (%s); it fails in its turn", self.cav, nxt, exc)

    # -- the ego's side of a frame ------------------------------------------------------------------
    def _await_flush(self, index: int) -> protocol.Flush | None:
        """The broker's flush of ``index``; under the real-time clock None if it missed the deadline."""
        if self.config.clock == VIRTUAL:
            self._wait(lambda: index in self.inbox.flushes, timeout_s=FLUSH_WAIT_S, what=f"flush of frame {index}")
        else:
            deadline_ns = self.pacer.deadline_wall_ns(index, self.config.deadline_ms)
            while index not in self.inbox.flushes and (left := (deadline_ns - time.time_ns()) / 1e9) > 0:
                self._pump(min(left, 0.02))
            # What is already queued was received (its latency counts from its arrival stamp), even
            # when this process runs behind the wall clock.
            self._drain()
        return self.inbox.flushes.get(index)

    def _take_flush(self, index: int, flush: protocol.Flush) -> None:
        """Wait for the packets the flush says were delivered, book what each sender used of its
        allowance, and start frame index + 1 early (beacon and encoding)."""
        delivered = [(o.sender, o.seq) for o in flush.outcomes if o.status == "delivered"]
        self._wait(lambda: set(delivered) <= {(p.sender, p.seq) for p in self.inbox.packets(index)},
                   timeout_s=DELIVERED_WAIT_S, what=f"delivered packets of frame {index}", fatal=False)
        got = {(p.sender, p.seq): p.n_bytes for p in self.inbox.packets(index)}
        self.allowances.book_delivered({s: got[(s, q)] for s, q in delivered if (s, q) in got})
        self._beacon_next_early(index)
        self._encode_next_ahead(index)

    def _close_ego_frame(self, index: int, timestamp: str, pose: torch.Tensor, own: OwnFrame,
                         start_lag_ms: float) -> None:
        from vogs_cp.scenarios import collaborative_gt, ego_gt

        flush = self._await_flush(index)
        if flush is not None:
            self._take_flush(index, flush)
        poses = {s: beacon_pose(b) for s, b in self.inbox.beacons_of(index).items() if s != self.cav}
        arrivals = Arrivals(self.inbox.packets(index), list(flush.outcomes) if flush is not None else None, poses,
                            peers=tuple(p for p in self.setup.peers if p != self.cav),
                            departed=frozenset(self.inbox.departed),
                            skipped=frozenset(self.inbox.skipped.get(index, ())),
                            rejected=dict(self.inbox.rejected.get(index, {})))
        row = self.closer.close(
            frame=index, timestamp=timestamp, t_capture_ns=self.pacer.t_capture_ns(index), ego_pose=pose, own=own,
            arrivals=arrivals,
            gt_collab=collaborative_gt(self.scenario, self.cav, timestamp, self.grid, range_m=self.config.comm_range_m,
                                       mode=self.config.gt),
            gt_ego=ego_gt(self.scenario, self.cav, timestamp, self.grid, mode=self.config.gt),
            start_lag_wall_ms=start_lag_ms,
        )
        if flush is None:  # real-time clock, closed at the deadline: what arrived is what was used
            used = (PacketStatus.FUSED, PacketStatus.LATE, PacketStatus.REJECTED)
            self.allowances.book_delivered({e.sender: e.bytes for e in row.rx
                                            if e.status in used and e.from_frame is None})
        self.inbox.closed_frame, self.closed_pose = index, pose
        if self.viz is not None:
            self._log_ego_frame(row)
        append_line(self.out / FRAMES_FILE, row)
        self._write_skipped_rows()
        # after every frame: a run that stops later still has this ego's scores so far
        write_ego_part(self.out, self.closer.part())
        counters = {"rx_bytes": row.rx_bytes, "n_gaussians_fused": row.n_gaussians_fused}
        self._put_stats(index, "ego", counters)

    def _log_ego_frame(self, row: FrameRow) -> None:
        from vogs_cp.scenarios import collaborative_gt

        at = dict(frame=row.frame, t_sim_ns=row.t_capture_ns)
        for sender, gaussians in self.closer.last_received.items():
            self.viz.log_gaussians(f"world/{self.cav}/received/{sender}", gaussians, **at)
        if self.closer.last_fused is not None:
            self.viz.log_gaussians(f"world/{self.cav}/fused", self.closer.last_fused, **at)
        gt = collaborative_gt(self.scenario, self.cav, row.timestamp, self.grid, range_m=self.config.comm_range_m,
                              mode=self.config.gt)
        self.viz.log_occupancy(self.cav, pred_labels=self.closer.last_labels, gt_labels=gt, grid=self.grid, **at)
        self.viz.log_metrics(
            self.cav,
            bytes_by_sender={e.sender: e.bytes for e in row.rx if e.sender != self.cav},
            latency_ms_by_sender={e.sender: e.latency_ms for e in row.fused_entries()},
            iou=row.iou, miou=row.miou, **at,
        )

    def close(self) -> None:
        self.encoding.shutdown()
        if self.viz is not None:
            self.viz.close()


def run_agent(config: RunConfig, setup: AgentSetup, zenoh_config) -> int:
    agent = None
    stopping = False  # SIGTERM or SIGINT: before the agent exists too (waiting for the router, loading models)

    def on_signal(signum, _frame):
        nonlocal stopping
        stopping = True
        if agent is not None:
            agent.stop = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    # The launcher starts the broker and its agents together: wait here for the router to listen.
    if config.connect:
        log.info("agent %s: waiting for the router to listen on %s", setup.cav, ", ".join(config.connect))
        try:
            listening = wait_until_listening(config.connect, timeout_s=ROUTER_WAIT_S,
                                             gave_up=lambda: "stopped" if stopping else None)
        except ZenohConfigError:
            return 0  # stopped while it waited
        if not listening:
            raise AgentError(f"agent {setup.cav}: no Zenoh router listens on {', '.join(config.connect)} "
                             f"after {ROUTER_WAIT_S:.0f} s")
    with Bus(zenoh_config, run=setup.run_id) as bus:
        try:
            agent = VehicleAgent(config, setup, bus)
            agent.stop = stopping
            return agent.run()
        except AgentError:
            if agent is not None and agent.stop:
                return 0
            raise
        finally:
            if agent is not None:
                agent.close()
