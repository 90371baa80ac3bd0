"""One vehicle process: replay its CAV, beacon, encode, package and send; as an ego also receive,
fuse, splat, score and log (docs/RUNTIME.md gives the frame protocol).

The parts: ``Inbox`` (what arrived), ``FramePacer`` (when frames happen), ``EncodeAhead`` (encoding
on a worker thread), ``Sender`` (beacon and packets), ``AllowanceBook`` and ``EgoFrameCloser`` (the
ego's frame). ``VehicleAgent`` only waits for events and passes them between those parts and Zenoh.
"""

from __future__ import annotations

import json
import logging
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import torch

from vogs_cp import protocol
from vogs_cp.agents.checkpoints import choose_fallback, choose_models, resolve_device
from vogs_cp.agents.config import RunConfig
from vogs_cp.agents.recording import parse_rerun_spec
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
from vogs_cp.agents.runtime.encoding import EncodeAhead, PendingFrame, lower_priority
from vogs_cp.agents.runtime.inbox import Inbox
from vogs_cp.agents.runtime.inputs import InputLog
from vogs_cp.agents.runtime.models import make_encoder, make_fusion
from vogs_cp.agents.runtime.pacing import REALTIME, VIRTUAL, FramePacer
from vogs_cp.agents.runtime.sender import Sender, beacon_pose
from vogs_cp.agents.runtime.session import SESSION_LOST_EXIT, Bus, SessionLost
from vogs_cp.agents.runtime.shedding import MAX_STRIDE, LoadShedder
from vogs_cp.agents.runtime.stall import StallWatch, report_stall
from vogs_cp.broker.zenoh_config import ZenohConfigError, wait_until_listening
from vogs_cp.errors import VogsCpError
from vogs_cp.final_counts import write_final_counts
from vogs_cp.lifeline import END_ROLE, LAUNCHER_GONE, STOP_SIGNALS, LauncherWatch, PauseWatch
from vogs_cp.scenarios.errors import ScenarioError
from vogs_cp_core import VoxelGrid, transform_gaussians

log = logging.getLogger(__name__)

INBOX_AHEAD = {VIRTUAL: 4, REALTIME: 10}  # frames past the one in work an agent accepts messages of
BEACON_WAIT_S = 30.0
FLUSH_WAIT_S = 120.0
TICK_WAIT_S = 600.0
DELIVERED_WAIT_S = 2.0  # packets the broker delivered before its flush: in order on one link, never fatal
ROUTER_WAIT_S = 120.0  # for the router of --connect to listen
# real-time clock: how much an ego lowers the priority of its encoder worker and of its main thread (after its
# beacon thread started): its senders' packets have a deadline, its own work only has to keep up
EGO_NICE = (10, 5)
CATCH_UP = 3  # real-time clock: an ego this many frames behind drops a frame it has no own Gaussians of
LAST_FLUSH_WAIT_S = 10.0  # how long a sender waits, after its last frame, for the broker to close it
# A lost link takes the launcher's token with it, a moment before the link's own event: how long a departure of
# the launcher waits for that event
LINK_GRACE_S = 0.5


class AgentError(VogsCpError):
    """The agent cannot go on (its scenario, its peers or its link failed)."""


@dataclass
class _LiveState:
    """Where the real-time pipeline stands (``VehicleAgent._run_live``)."""

    next_encode: int  # the frames before it were given to the encoder or dropped
    next_close: int  # an ego's: the frames before it are closed or dropped (a sender: past the last)
    in_work: int | None = None  # the frame the encoder worker holds
    encoded: dict = None  # frame -> (dataset frame or None, its OwnFrame or PendingFrame), done by the worker
    unsent: set = None  # encoded frames not packaged yet
    start_lag_ms: dict = None  # frame -> wall ms from its capture to the worker starting it
    announced: int = -1  # an ego that sends to nobody: the newest frame whose sender Stats went out at capture
    shedder: LoadShedder | None = None  # its load level: a sender's stride and fallback, an ego's fallback

    def __post_init__(self) -> None:
        self.encoded, self.unsent, self.start_lag_ms = {}, set(), {}

    def in_flight(self) -> set[int]:
        """Frames the worker holds or whose own side is not done yet."""
        return {*self.unsent, *(() if self.in_work is None else (self.in_work,))}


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
    def __init__(self, config: RunConfig, setup: AgentSetup, bus: Bus, *, pauses: PauseWatch | None = None) -> None:
        """``pauses``: this process's pauses, which tell a session lost to a pause from the launcher's departure."""
        from vogs_cp.scenarios import open_dataset

        self.config, self.setup, self.bus, self.cav, self.pauses = config, setup, bus, setup.cav, pauses
        self.out = Path(config.out)
        self.grid = VoxelGrid()
        self._step("opening the scenario")
        self.scenario = open_dataset(setup.data_root).scenario(setup.scenario, split=setup.split)
        self.timestamps = self.scenario.timestamps[: setup.n_frames]
        # Real-time clock: frame 0's wall time comes with --t0-wall-ns (a rejoining agent) or, once every agent
        # is ready, in the launcher's start Stats (``start``).
        self.pacer: FramePacer | None = None
        if config.clock == VIRTUAL or setup.t0_wall_ns is not None:
            self.pacer = FramePacer(config.clock, len(self.timestamps), config.speed, setup.t0_wall_ns,
                                    self._capture_ns())
        signer, verifier = load_keys(config, setup)
        self.inbox = Inbox(latency_ms=self._latency_ms, me=self.cav, verifier=verifier,
                           ahead=INBOX_AHEAD[config.clock])
        self.signer = signer
        self._step("loading the models")
        is_ego = self.cav in setup.egos
        fusion, fallback_fusion = self._load_models(with_fusion=is_ego)
        self.sender = Sender(self.cav, self.grid, config.codec_spec, config.selection, config.seed,
                             config.comm_range_m, config.pose_noise, signer, receiver_view=self._receiver_view(),
                             capture_ns=self._capture_ns())
        self.allowances = AllowanceBook(config.budget if is_ego else None)
        self.closer = EgoFrameCloser(self.cav, self.grid, fusion, self.encoder.name, config.deadline_ms,
                                     config.latency_compensation, config.comm_range_m,
                                     fallback_fusion) if is_ego else None
        self.viz = None
        if parse_rerun_spec(setup.rerun).mode != "none":  # rerun only for a recording: its import takes 0.5 s of
            from vogs_cp.agents.runtime.scene import open_scene_logger  # CPU and starts 3 threads

            self.viz = open_scene_logger(setup.rerun, recording_id=setup.recording_id or setup.run_id,
                                         process_name=self.cav, out=self.out, grid=self.grid,
                                         ego=self.cav if self.cav == setup.egos[0] else None)
        # A sender refines only the anchors its receivers' ROIs can get (agents/runtime/encoding.py).
        staged = self.closer is None and getattr(self.encoder, "staged", False)
        self.anchors = self.encoder.anchors() if staged else None
        self.fallback_anchors = self.fallback_encoder.anchors() if staged and self.fallback_encoder else None
        self.encoding = EncodeAhead(load=self._load_frame, encoder=self.encoder,
                                    sums=self.closer.sums if self.closer else None, name=self.cav, staged=staged,
                                    nice=EGO_NICE[0] if self.closer is not None and config.clock != VIRTUAL else 0,
                                    fallback=self.fallback_encoder)
        self.beaconed: dict[int, torch.Tensor] = {}  # frames whose beacon went out early -> the pose claimed
        self.closed_pose: torch.Tensor | None = None  # the ego's pose in its last closed frame
        self.current = -1  # the frame in work
        self.skipped: set[int] = set()  # real-time clock: frames this agent skipped (announced)
        self.sent_packets, self.sent_bytes = 0, 0
        self.inputs = InputLog(self.cav, self.out, strict=config.strict)
        self._input_drops: dict[int, str] = {}  # frames this CAV takes no part in (a flawed file) -> why
        self.stop = False
        self._allowance_lock = threading.Lock()  # real-time clock: the beacon thread grants, the loop books
        self._beacon_error: BaseException | None = None
        self._live: _LiveState | None = None  # the real-time pipeline's state, once _run_live starts

    def _load_models(self, *, with_fusion: bool):
        """The encoder and, under the real-time clock, the fallback checkpoint's (--fallback: what this agent
        encodes with while it falls behind) -> (the fusion, the fallback's fusion), with_fusion (an ego) only."""
        config = self.config
        models = choose_models(config.encoder, config.fusion, config.checkpoint)
        device = resolve_device(config.device)
        self.fallback = choose_fallback(config.fallback, clock=config.clock, models=models,
                                        checkpoint=config.checkpoint)

        def encoder(checkpoint: str | None):
            return make_encoder(models.encoder, self.scenario, grid=self.grid, max_gaussians=config.max_gaussians,
                                device=device, checkpoint=checkpoint)

        self.encoder = encoder(config.checkpoint)
        self.fallback_encoder = None if self.fallback is None else encoder(self.fallback)
        if not with_fusion:
            return None, None
        fusion = make_fusion(models.fusion, device=device, checkpoint=config.checkpoint)
        return fusion, None if self.fallback is None else make_fusion(models.fusion, device=device,
                                                                       checkpoint=self.fallback)

    def _capture_ns(self) -> tuple[int, ...]:
        """The simulated capture time of each frame of the run: the scenario's (a gap spans its time)."""
        return tuple(self.scenario.t_capture_ns(i) for i in range(len(self.timestamps)))

    def _step(self, what: str) -> None:
        """Log a start-up step: the launcher names the last one of an agent that is not ready in time. An agent
        whose run is over by then (``_check_run``) goes no further."""
        self._check_run(f"starting up (next step: {what})")
        log.info("agent %s step: %s", self.cav, what)

    def _check_run(self, doing: str) -> None:
        """``SessionLost`` once this agent's session has lost its router (after a pause past Zenoh's lease the run
        has counted it gone), ``AgentError`` once the launcher has left the run or ended it (this agent may run on
        another host, out of reach of the launcher's stop by pid). A lost link takes every token with it, the
        launcher's a moment before the link's own event: a launcher's token gone waits ``LINK_GRACE_S`` for that
        event, and counts as the link's loss when this agent was paused just before (``pauses``). Else it is the
        launcher's departure, even when the link goes too (the broker stops when the launcher goes: 4 ms later
        here, while a pause's tokens went 6 ms before its link's event)."""
        watch = self.bus.launcher
        left = watch.left if watch is not None else None
        inbox = getattr(self, "inbox", None)
        if left is None and inbox is not None and protocol.LAUNCHER_ID in inbox.departed:
            left = LAUNCHER_GONE
        if left is None and self.bus.link_lost_at is None:
            return
        if left == LAUNCHER_GONE:
            deadline = time.monotonic() + LINK_GRACE_S
            while self.bus.link_lost_at is None and time.monotonic() < deadline:
                time.sleep(0.02)
        lost = self.bus.link_lost_at
        if lost is not None and (left is None or left == LAUNCHER_GONE and self.pauses is not None
                                 and self.pauses.pause_before(lost) is not None):
            raise SessionLost(f"agent {self.cav}: its session to the Zenoh router was lost while it was {doing}")
        raise AgentError(f"agent {self.cav}: {left} while this agent was {doing}")

    def _latency_ms(self, frame: int, t_arrival_wall_ns: int) -> float | None:
        return None if self.pacer is None else self.pacer.latency_ms(frame, t_arrival_wall_ns)

    def _receiver_view(self) -> protocol.ReceiverView | None:
        """What a receiver's cameras see (the view policies, protocol.VIEW_POLICIES): the dataset's mounting,
        read off this CAV's first frame."""
        if self.config.selection not in protocol.VIEW_POLICIES:
            return None
        from vogs_cp.scenarios import load_frame

        for timestamp in self.timestamps:  # the first frame this CAV can read: the mounting is the same in all
            if self.scenario.has(self.cav, timestamp):
                try:
                    return protocol.camera_view(load_frame(self.scenario, self.cav, timestamp, images=False).cameras)
                except ScenarioError:
                    continue
        raise AgentError(f"agent {self.cav}: no frame of {self.scenario.path / self.cav} can be read, so its "
                         f"cameras (for --selection {self.config.selection}) are unknown")

    def _load_frame(self, index: int):
        from vogs_cp.scenarios import load_frame

        return load_frame(self.scenario, self.cav, self.timestamps[index], image_size=self.encoder.image_size,
                          images=self.encoder.needs_images or self.viz is not None)

    # -- events -------------------------------------------------------------------------------
    def start(self) -> None:
        # Compiled kernels load before the agent says it is alive, so the run's clock leaves them out.
        self._step("warming up the encoder (compiled kernels, one blank frame)")
        self.encoder.warm_up()
        if self.fallback_encoder is not None:
            self._step("warming up the fallback encoder (--fallback)")
            self.fallback_encoder.warm_up()
        self._step("warming up the codec and signatures")
        self.sender.warm_up()
        if self.closer is not None:
            self._step("warming up the fusion, splat and metric kernels")
            self.closer.warm_up()
        self._step("subscribing")
        self.bus.subscribe("beacon")
        if self.config.clock == VIRTUAL:
            self.bus.subscribe("clock")
        self.bus.subscribe("flush", dst=self.cav)  # a sender's: the broker has all it sent of a frame
        if self.closer is not None:
            self.bus.subscribe("rx", dst=self.cav)
            self.bus.subscribe("stats")  # a sender's Stats says when it skipped a frame (and the launcher's start)
        elif self.config.clock != VIRTUAL:
            self.bus.subscribe("stats", agent=protocol.LAUNCHER_ID)  # the launcher's start: frame 0's wall time
        else:
            self.bus.subscribe("stats")  # an ego that drops a frame (a flawed file) says so: no beacon to wait for
        self.bus.watch_alive()
        if self.config.clock != VIRTUAL:  # the beacon thread reads no file: every pose before the agent is ready,
            self._true_poses = self._load_poses(0)  # not inside frame 0's start grace
        self.bus.declare_alive(self.cav)
        self._step("ready")
        if self.pacer is None:  # real-time clock: frame 0 is captured a grace after every agent is ready
            self._wait(lambda: self.inbox.start_wall_ns is not None, timeout_s=self.config.start_timeout_s,
                       what="the launcher's start (every agent ready; --start-timeout)")
            self.pacer = FramePacer(self.config.clock, len(self.timestamps), self.config.speed,
                                    self.inbox.start_wall_ns, self._capture_ns())
            log.info("agent %s: frame 0 is captured at wall time %d, in %.0f ms", self.cav, self.pacer.t0_wall_ns,
                     (self.pacer.t0_wall_ns - time.time_ns()) / 1e6)

    def _pump(self, timeout_s: float) -> None:
        """Handle one event (or none within the timeout)."""
        event = self.bus.next_event(timeout_s)
        if event is None:
            return
        self.inbox.add(event)
        for frame, packet in self.inbox.take_late():
            if frame in self._input_drops or self.closed_pose is None:
                continue  # a frame this ego dropped (a flawed file) has no pose to move its packets from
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
            self._check_run(f"waiting for {what}")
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
        if self.config.clock != VIRTUAL:
            self._run_live(index)
        while self.config.clock == VIRTUAL and index < len(self.timestamps):
            self._wait(lambda i=index: i in self.inbox.ticks, timeout_s=TICK_WAIT_S, what=f"clock tick {index}")
            timestamp = self.timestamps[index]
            if self.scenario.has(self.cav, timestamp):
                self.frame(index, timestamp)
            else:  # its window moves on as for a frame worked on, or a long absence loses the later ticks
                self.current = self.inbox.current = index
                self._drop_for_input(index, self.inputs.absent(index, timestamp, self.scenario.path / self.cav))
                self.inbox.forget_before(index)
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
            # A fresh process has no replay state: an old genuine tick replayed to it would pass. It takes no tick
            # below the newest frame the launcher says, signed and fresh, it has ticked (TICKED_ROLE).
            self.inbox.behind = self.inbox.ahead = len(self.timestamps)  # any tick of the run, until the first
            self._wait(lambda: self.inbox.ticked is not None, timeout_s=TICK_WAIT_S,
                       what="the launcher's word of its newest tick, to rejoin at")
            bound = self.inbox.ticked
            self._wait(lambda: any(t >= bound for t in self.inbox.ticks), timeout_s=TICK_WAIT_S,
                       what=f"a clock tick of frame {bound} or later, to rejoin at")
            first = min(t for t in self.inbox.ticks if t >= bound)
            self.inbox.behind, self.inbox.ahead = Inbox.behind, INBOX_AHEAD[VIRTUAL]
        else:
            first = self.pacer.newest_captured(time.time_ns()) + 1
        self.inbox.current = first - 1
        self._put_stats(first, "rejoin", {})  # the broker waits for this agent from this frame on
        log.info("agent %s rejoins the run at frame %d", self.cav, first)
        return first

    def _start_lag_ms(self, index: int) -> float:
        """Real-time clock: how long after its capture this agent started frame ``index`` (0 under the virtual clock)."""
        return 0.0 if self.config.clock == VIRTUAL else (time.time_ns() - self.pacer.wall_ns(index)) / 1e6

    def frame(self, index: int, timestamp: str) -> None:
        self.current = self.inbox.current = index
        start_lag_ms = self._start_lag_ms(index)
        pose = self.beaconed.pop(index, None)
        if pose is None:
            try:
                pose = self._send_beacon(index)
            except ScenarioError as exc:  # its YAML: this CAV takes no part in the frame
                self.encoding.discard([index])
                self._drop_for_input(index, self.inputs.frame_dropped(index, timestamp, exc))
                return
        watch = StallWatch(f"its own encoding of frame {index}")
        while not self.encoding.wait(index, timeout_s=0.01):  # events keep coming in meanwhile
            if self.stop:
                raise AgentError("stopped")
            if (waited := watch.check()) is not None:
                report_stall(log, f"agent {self.cav}", watch, waited)
            self._drain()
        try:
            cav_frame, own = self.encoding.result(index)
        except ScenarioError as exc:  # its YAML or a camera image
            self._drop_for_input(index, self.inputs.frame_dropped(index, timestamp, exc))
            return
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

    def _send_packets(self, index: int, pose: torch.Tensor, own: OwnFrame | PendingFrame, start_lag_ms: float,
                      *, wait: bool = True) -> None:
        """One packet per ego in range, once their beacons are here; then "sent everything" to the broker.
        ``wait``: wait for the beacons (virtual clock); the real-time pipeline calls it once they are in or
        the deadline has passed, and an ego whose beacon is missing gets none. A staged frame is refined
        then, for the anchors those egos need."""
        timestamp = self.timestamps[index]
        receivers = sorted(e for e in self.setup.egos if e != self.cav and self.scenario.has(e, timestamp))
        if wait:  # an ego that drops the frame (its Stats say skipped) sends no beacon of it
            self._wait(lambda: self.inbox.has_beacons([r for r in receivers
                                                      if r not in self.inbox.skipped.get(index, ())], index),
                       timeout_s=BEACON_WAIT_S, what=f"beacons of frame {index}", fatal=False)
        if isinstance(own, PendingFrame):
            beacons = [b for r in receivers if (b := self.inbox.beacons.get((r, index))) is not None]
            anchors = self.fallback_anchors if own.fallback else self.anchors
            own = self.encoding.finish(own, self.sender.needed_anchors(pose, beacons, *anchors))
        # n_gaussians: those this vehicle made this frame (a staged sender's: of the anchors refined)
        counters: dict[str, float] = {"encode_wall_ms": own.encode_wall_ms, "n_gaussians": len(own.gaussians)}
        for receiver in receivers:
            beacon = self.inbox.beacons.get((receiver, index))
            outgoing = None if beacon is None else self.sender.package(index, pose, own.gaussians, beacon)
            if outgoing is None:
                continue
            self.bus.put("tx", outgoing.data, src=self.cav, dst=outgoing.receiver)
            append_line(self.out / TX_FILE, replace(outgoing.record, start_lag_wall_ms=round(start_lag_ms, 3),
                                                    fallback=own.fallback or None))
            counters[f"bytes_to/{receiver}"] = outgoing.record.bytes
            self.sent_packets += 1
            self.sent_bytes += outgoing.record.bytes
        self._put_stats(index, "sender", counters)

    def _put_stats(self, frame: int, role: str, counters: dict[str, float]) -> None:
        """Signed Stats; a sender's also carry what the inbox has dropped so far ("dropped/<kind>/<reason>")."""
        if role == "sender" and self._live is not None and self._sends_to_nobody() and frame <= self._live.announced:
            return  # said at its capture (_announce_captured): a second sender Stats of the frame is a replay
        if role == "sender":
            counters = {**counters, **{f"dropped/{k}": float(v) for k, v in self.inbox.dropped.items()},
                        **{f"late_control/{k}": float(v) for k, v in self.inbox.late_control.items()}}
        stats = protocol.Stats(self.cav, frame, role, counters)
        self.bus.put("stats", protocol.encode(stats, signer=self.signer), agent=self.cav)

    def _encode_next_ahead(self, index: int) -> None:
        """Start encoding frame index + 1 once its capture time has come (its tick, or its wall time)."""
        nxt = index + 1
        if self._has_begun(nxt) and self.scenario.has(self.cav, self.timestamps[nxt]):
            self.encoding.start(nxt)

    def _drop_for_input(self, index: int, reason: str) -> None:
        """This CAV takes no part in frame ``index`` (a dataset file it lacks or cannot read): it sends nothing,
        and an ego also writes a skipped row; both say why (``reason``: "input: <file>: <what>")."""
        self._input_drops[index] = reason
        self._drop_send(index, "input", reason)
        if self.closer is not None:
            self.inbox.closed_frame = index
            self._drop_close(index, reason)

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
        if self.config.clock == VIRTUAL:  # real-time: the ego closes at the deadline with what is here
            self._wait(lambda: set(delivered) <= {(p.sender, p.seq) for p in self.inbox.packets(index)},
                       timeout_s=DELIVERED_WAIT_S, what=f"delivered packets of frame {index}", fatal=False)
        got = {(p.sender, p.seq): p.n_bytes for p in self.inbox.packets(index)}
        with self._allowance_lock:
            self.allowances.book_delivered({s: got[(s, q)] for s, q in delivered if (s, q) in got})
        if self.config.clock == VIRTUAL:  # the real-time clock beacons at capture and encodes the newest frame
            self._beacon_next_early(index)
            self._encode_next_ahead(index)

    def _close_ego_frame(self, index: int, timestamp: str, pose: torch.Tensor, own: OwnFrame,
                         start_lag_ms: float) -> None:
        from vogs_cp.scenarios import collaborative_gt, ego_gt

        flush = self._await_flush(index) if self.config.clock == VIRTUAL else self.inbox.flushes.get(index)
        if flush is not None:
            self._take_flush(index, flush)
        try:  # another CAV's flawed cloud is left out of the GT; the ego's own costs the frame its scores
            gt_collab = collaborative_gt(self.scenario, self.cav, timestamp, self.grid,
                                         range_m=self.config.comm_range_m, mode=self.config.gt,
                                         on_flaw=self.inputs.gt_flaw(index, timestamp))
            gt_ego = ego_gt(self.scenario, self.cav, timestamp, self.grid, mode=self.config.gt)
        except ScenarioError as exc:
            self.inbox.closed_frame, self.closed_pose = index, pose
            self._drop_close(index, self.inputs.frame_dropped(index, timestamp, exc))
            return
        poses = {s: beacon_pose(b) for s, b in self.inbox.beacons_of(index).items() if s != self.cav}
        arrivals = Arrivals(self.inbox.packets(index), list(flush.outcomes) if flush is not None else None, poses,
                            peers=tuple(p for p in self.setup.peers if p != self.cav),
                            departed=frozenset(self.inbox.departed),
                            skipped=frozenset(self.inbox.skipped.get(index, ())),
                            rejected=dict(self.inbox.rejected.get(index, {})))
        row = self.closer.close(
            frame=index, timestamp=timestamp, t_capture_ns=self.pacer.t_capture_ns(index), ego_pose=pose, own=own,
            arrivals=arrivals, gt_collab=gt_collab, gt_ego=gt_ego, start_lag_wall_ms=start_lag_ms,
            between=None if self._live is None else (lambda: self._live_encode_stage(len(self.timestamps))),
        )
        if flush is None:  # real-time clock, closed at the deadline: what arrived is what was used
            used = (PacketStatus.FUSED, PacketStatus.LATE, PacketStatus.REJECTED)
            with self._allowance_lock:
                self.allowances.book_delivered({e.sender: e.bytes for e in row.rx
                                                if e.status in used and e.from_frame is None})
        self.inbox.closed_frame, self.closed_pose = index, pose
        if self.viz is not None:
            self._log_ego_frame(row, gt_collab)
        append_line(self.out / FRAMES_FILE, row)
        # after every frame: a run that stops later still has this ego's scores so far
        write_ego_part(self.out, self.closer.part())
        counters = {"rx_bytes": row.rx_bytes, "n_gaussians_fused": row.n_gaussians_fused}
        self._put_stats(index, "ego", counters)

    def _log_ego_frame(self, row: FrameRow, gt: torch.Tensor) -> None:
        at = dict(frame=row.frame, t_sim_ns=row.t_capture_ns)
        for sender, gaussians in self.closer.last_received.items():
            self.viz.log_gaussians(f"world/{self.cav}/received/{sender}", gaussians, **at)
        if self.closer.last_fused is not None:
            self.viz.log_gaussians(f"world/{self.cav}/fused", self.closer.last_fused, **at)
        self.viz.log_occupancy(self.cav, pred_labels=self.closer.last_labels, gt_labels=gt, grid=self.grid, **at)
        self.viz.log_metrics(
            self.cav,
            bytes_by_sender={e.sender: e.bytes for e in row.rx if e.sender != self.cav},
            latency_ms_by_sender={e.sender: e.latency_ms for e in row.fused_entries()},
            iou=row.iou, miou=row.miou, **at,
        )

    # -- the real-time clock: a live pipeline (docs/RUNTIME.md, "One frame t under the real-time clock") ---------
    def _run_live(self, first: int) -> None:
        """Frames from ``first`` on, in three stages that overlap across frames: a beacon thread publishes each
        frame's beacon at its capture; the encoder worker takes the newest captured frame whenever it is
        free (frames it never got to are dropped at ``encode``); this thread packages and sends what the
        worker finished (dropped at ``package`` when that is after the frame's deadline) and, for an ego,
        closes the newest frame whose flush is complete or whose deadline has passed, with its latest own
        Gaussians (older frames it did not get to are dropped at ``close``)."""
        n = len(self.timestamps)
        beacons = threading.Thread(target=self._beacon_clock, args=(first,), name=f"beacon-{self.cav}", daemon=True)
        self._beacons_stop = threading.Event()
        beacons.start()
        if self.closer is not None:
            lower_priority(EGO_NICE[1])
        self._live = _LiveState(next_encode=first, next_close=first if self.closer is not None else n,
                                announced=first - 1, shedder=self._shedder())
        live = self._live
        try:
            while True:
                if self.stop:
                    raise AgentError("stopped")
                if self._beacon_error is not None:
                    raise AgentError(f"agent {self.cav}: its beacons failed: {self._beacon_error}")
                self._check_run(f"at frame {self.current}")
                self._drain()  # what arrived while a stage worked counts before any decision
                self._announce_captured(n)
                self._live_encode_stage(n)
                self._live_send_stage()
                if self.closer is not None:
                    self._live_close_stage()
                open_frames = [live.next_encode, live.next_close, *live.unsent, *([live.in_work] if live.in_work
                                                                                    is not None else [])]
                oldest = min(open_frames)
                if oldest >= n:
                    break
                if oldest > self.inbox.current:
                    self.current = self.inbox.current = oldest
                    self.inbox.forget_before(max(0, oldest - 1))
                self._pump(0.005)
        finally:
            self._beacons_stop.set()
            beacons.join(timeout=5.0)

    def _load_poses(self, first: int) -> dict[int, torch.Tensor]:
        """The true LiDAR poses of the frames to come, read before frame ``first``: the beacon thread reads no file.
        A frame whose YAML is missing or unreadable has none: this CAV takes no part in it (``_input_drops``)."""
        from vogs_cp.scenarios import load_lidar_pose

        poses = {}
        for i in range(first, len(self.timestamps)):
            timestamp = self.timestamps[i]
            if not self.scenario.has(self.cav, timestamp):
                self._input_drops[i] = self.inputs.absent(i, timestamp, self.scenario.path / self.cav)
                continue
            try:
                poses[i] = load_lidar_pose(self.scenario, self.cav, timestamp)
            except ScenarioError as exc:
                self._input_drops[i] = self.inputs.frame_dropped(i, timestamp, exc)
        return poses

    def _beacon_clock(self, first: int) -> None:
        """Beacon thread: each frame's beacon at its capture on the wall clock, whatever the loop is busy with
        (the senders package a frame for an ego only once its beacon is in: an ego that is behind must not
        hold its senders up)."""
        try:
            for index in range(first, len(self.timestamps)):
                while (delay := (self.pacer.wall_ns(index) - time.time_ns()) / 1e9) > 0:
                    if self._beacons_stop.wait(delay):
                        return
                if self._beacons_stop.is_set():
                    return
                if index not in self._true_poses:  # no part in this frame (a flawed file)
                    continue
                departed = set(self.inbox.departed)
                peers = [p for p in self.setup.peers if p != self.cav and p not in departed]
                with self._allowance_lock:
                    beacon = self.sender.beacon(index, self._true_poses[index], self.allowances.grant(peers))
                self.bus.put("beacon", protocol.encode(beacon, signer=self.signer), agent=self.cav)
                self.beaconed[index] = beacon_pose(beacon)
        except BaseException as exc:  # noqa: BLE001 - the loop raises it, naming the agent
            log.exception("agent %s: the beacon thread failed", self.cav)
            self._beacon_error = exc

    def _pose_of(self, index: int) -> torch.Tensor:
        """The pose this agent claimed in its beacon of ``index`` (the beacon thread's; computed if not yet out)."""
        pose = self.beaconed.get(index)
        if pose is None:
            from vogs_cp.agents.runtime.sender import noisy_pose

            sigma_m, sigma_deg = self.config.pose_noise
            pose = noisy_pose(self._true_poses[index], sigma_m=sigma_m, sigma_deg=sigma_deg, seed=self.config.seed,
                              cav=self.cav, frame=index)
        return pose

    def _sends_to_nobody(self) -> bool:
        return self.closer is not None and self.cav == self.setup.egos[0] and len(self.setup.egos) == 1

    def _announce_captured(self, n: int) -> None:
        """An ego that sends to nobody tells the broker at each capture that it has sent all of that frame (its
        sender Stats): the broker flushes a frame once every agent has, and waiting for this ego's own encoding
        held every flush past the deadline (the ego then closed without knowing what was delivered). Its later
        Stats of the frame change nothing at the broker."""
        live = self._live
        if not self._sends_to_nobody():
            return
        newest = min(self.pacer.newest_captured(time.time_ns()), n - 1)
        while live.announced < newest:
            live.announced += 1
            self._put_stats(live.announced, "sender", {"announced_at_capture": 1.0})

    def _shedder(self) -> LoadShedder | None:
        """This agent's load levels under the real-time clock (agents/runtime/shedding.py): a sender's fallback
        (--fallback) then strides (--no-shedding: none), an ego's fallback alone; None when it has neither."""
        fallback = self.fallback is not None
        if self.closer is not None:
            return LoadShedder(fallback=True, max_stride=1) if fallback else None
        senders = sorted(p for p in self.setup.peers if p not in self.setup.egos)
        if self.cav not in senders or not (fallback or self.config.shedding):
            return None
        return LoadShedder(phase=senders.index(self.cav), fallback=fallback,
                           max_stride=MAX_STRIDE if self.config.shedding else 1)

    def _live_encode_stage(self, n: int) -> None:
        live, now = self._live, time.time_ns()
        if live.in_work is not None and self.encoding.done(live.in_work):
            index, live.in_work = live.in_work, None
            try:
                cav_frame, own = self.encoding.result(index)
            except ScenarioError as exc:  # an unreadable camera image costs that frame only
                self._input_drops[index] = self.inputs.frame_dropped(index, self.timestamps[index], exc)
                self._drop_send(index, "input", self._input_drops[index])
            else:
                live.encoded[index] = (cav_frame, own)
                live.unsent.add(index)
                if self.closer is not None and live.shedder is not None:  # an ego: late when its own Gaussians are
                    live.shedder.record(done_ms=(now - self.pacer.wall_ns(index)) / 1e6 * self.pacer.speed,
                                        deadline_ms=self.config.deadline_ms)
        if self._sends_to_nobody():
            # an ego that sends to nobody encodes no frame it has already closed
            for index in range(live.next_encode, min(live.next_close, n)):
                self._drop_send(index, "encode", "encode: the ego had closed the frame before the encoder was free")
            live.next_encode = max(live.next_encode, live.next_close)
        if live.in_work is not None or live.next_encode >= n:
            return
        newest = self.pacer.newest_captured(now)
        if newest < live.next_encode:
            return
        for index in range(live.next_encode, newest):
            if index in self._input_drops:
                self._drop_send(index, "input", self._input_drops[index])
            else:
                self._drop_send(index, "encode", "encode: a newer frame was captured before the encoder was free")
        live.next_encode = newest
        if newest in self._input_drops:  # no part in it: the next capture is the worker's
            self._drop_send(newest, "input", self._input_drops[newest])
            live.next_encode = newest + 1
            return
        if live.shedder is not None and not live.shedder.takes(newest):  # another sender's turn
            self._drop_send(newest, "encode", live.shedder.reason())
            live.next_encode = newest + 1
            return
        live.start_lag_ms[newest] = (now - self.pacer.wall_ns(newest)) / 1e6
        self.encoding.start(newest, fallback=live.shedder is not None and live.shedder.on_fallback)
        live.in_work, live.next_encode = newest, newest + 1

    def _live_send_stage(self) -> None:
        """Package and send each encoded frame once its receivers' beacons are in; past its deadline nothing is
        sent (a packet would be late; with --latency-compensation it is sent, the ego uses it a frame later)."""
        live = self._live
        for index in sorted(live.unsent):
            receivers = sorted(e for e in self.setup.egos if e != self.cav and self.scenario.has(e, self.timestamps[index]))
            now = time.time_ns()
            past = now > self.pacer.deadline_wall_ns(index, self.config.deadline_ms)
            if past and not self.config.latency_compensation and receivers:
                live.unsent.discard(index)
                self._drop_send(index, "package", "package: its Gaussians were ready after the frame's deadline")
                self._record_done(index, now)
                continue
            if not past and not self.inbox.has_beacons(receivers, index):
                continue  # the egos beacon at capture: theirs are on the way
            live.unsent.discard(index)
            cav_frame, own = live.encoded[index]
            pose = self._pose_of(index)
            if self.viz is not None:
                self.viz.log_agent(self.cav, frame=index, t_sim_ns=self.pacer.t_capture_ns(index), pose=pose,
                                   roi_min=self.grid.range_min, roi_max=self.grid.range_max,
                                   cameras=[(c.name, c.image, c.intrinsic, c.camera_to_lidar) for c in cav_frame.cameras
                                            if c.image is not None])
            self._send_packets(index, pose, own, live.start_lag_ms.get(index, 0.0), wait=False)
            if receivers:
                self._record_done(index, time.time_ns())
            if self.closer is None:
                del live.encoded[index]
            else:
                live.encoded[index] = (None, own)  # the ego keeps its own side for the close stage

    def _record_done(self, index: int, now_ns: int) -> None:
        """A sender's frame left the package stage (sent or dropped there) at ``now_ns``: its shedder learns
        how long after the capture that was, in simulated ms."""
        shedder = self._live.shedder
        if shedder is not None and self.closer is None:  # an ego's level follows its own Gaussians instead
            shedder.record(done_ms=(now_ns - self.pacer.wall_ns(index)) / 1e6 * self.pacer.speed,
                           deadline_ms=self.config.deadline_ms)

    def _drop_send(self, index: int, stage: str, reason: str) -> None:
        """This agent sends nothing for frame ``index``: its tx lines and its sender Stats say so (the broker
        and the egos then need not wait for it)."""
        log.info("agent %s drops frame %d at %s", self.cav, index, reason)
        self.skipped.add(index)
        self.encoding.discard([index])
        lag_ms = self._start_lag_ms(index)
        for receiver in sorted(e for e in self.setup.egos if e != self.cav):
            append_line(self.out / TX_FILE, TxRecord(self.cav, receiver, index, None, 0, 0, 0, self.config.codec,
                                                     status="skipped", start_lag_wall_ms=round(lag_ms, 3),
                                                     reason=reason))
        self._put_stats(index, "sender", {"skipped": 1.0, f"dropped_at/{stage}": 1.0})

    def _live_close_stage(self) -> None:
        """An ego closes its frames in order, each once its own Gaussians of it are done (they are waited
        for while the worker holds them: moving older ones instead costs a splat of the whole set on this
        thread) and its flush is complete with every packet it says was delivered, or its deadline has
        passed (a packet arriving after the deadline is late whenever the frame is closed). A frame the
        encoder never got to is scored with the latest own Gaussians, moved by the ego's own motion (the
        main thread would wait idle for the worker meanwhile), unless the ego is behind: a newer frame's own
        Gaussians are done and waiting, or it is ``CATCH_UP`` frames behind the wall clock; then it is dropped
        at ``close``, so a late frame does not make the next ones later."""
        live, now = self._live, time.time_ns()
        newest = min(self.pacer.newest_captured(now), len(self.timestamps) - 1)
        while live.next_close <= newest:
            index = live.next_close
            if index in self._input_drops:  # no part in it: no scores
                self._drop_close(index, self._input_drops[index])
                live.next_close += 1
                continue
            if index in live.in_flight():
                return  # its own Gaussians are in work (or being packaged): they come sooner than a re-splat
            own_index = self._own_for(index)
            if own_index != index:
                newer = any(i > index for i in (*live.encoded, *live.in_flight()))
                if own_index is None and newer:
                    self._drop_close(index, "close: the ego had no own Gaussians of it or before it (its encoder "
                                            "took a newer frame)")
                    live.next_close += 1
                    continue
                if own_index is None:
                    return
                waiting = [i for i in live.encoded if i > index and i not in live.unsent]
                if waiting or newest - index >= CATCH_UP:
                    why = (f"its own Gaussians of frame {min(waiting)} were waiting" if waiting
                           else f"it was {newest - index} frames behind the wall clock")
                    self._drop_close(index, f"close: the ego's encoder never took the frame and {why} (moving "
                                            f"older Gaussians costs a splat)")
                    live.next_close += 1
                    continue
            if not (self._flush_complete(index) or now > self.pacer.deadline_wall_ns(index, self.config.deadline_ms)):
                return
            self._close_live(index, own_index, now)
            return

    def _close_live(self, target: int, own_index: int, now: int) -> None:
        live = self._live
        own = live.encoded[own_index][1]
        if own_index != target:
            log.info("agent %s scores frame %d with its own Gaussians of frame %d, moved (its encoder never took "
                     "frame %d)", self.cav, target, own_index, target)
            motion = torch.linalg.inv(self._pose_of(target).double()) @ self._pose_of(own_index).double()
            own = replace(own, gaussians=transform_gaussians(own.gaussians, motion), sums=None, encode_wall_ms=0.0,
                          own_splat_wall_ms=0.0)
        for old in [i for i in live.encoded if i < own_index and i not in live.unsent]:
            del live.encoded[old]
        live.next_close = target + 1
        start_lag_ms = (now - self.pacer.wall_ns(target)) / 1e6
        self._close_ego_frame(target, self.timestamps[target], self._pose_of(target), own, start_lag_ms)

    def _own_for(self, index: int) -> int | None:
        """The frame whose own Gaussians close ``index``: its own when done, else the latest done before it;
        None while there are none."""
        live = self._live
        if index in live.encoded and index not in live.unsent:
            return index
        done = [i for i in live.encoded if i < index and i not in live.unsent]
        return max(done) if done else None

    def _flush_complete(self, index: int) -> bool:
        flush = self.inbox.flushes.get(index)
        if flush is None:
            return False
        delivered = {(o.sender, o.seq) for o in flush.outcomes if o.status == "delivered"}
        return delivered <= {(p.sender, p.seq) for p in self.inbox.packets(index)}

    def _drop_close(self, index: int, reason: str) -> None:
        """An ego frame with no row of scores: a skipped row that says which stage dropped it."""
        log.info("agent %s drops frame %d at %s", self.cav, index, reason)
        lag_ms = self._start_lag_ms(index)
        row = FrameRow.skipped(frame=index, t_capture_ns=self.pacer.t_capture_ns(index), ego=self.cav,
                               timestamp=self.timestamps[index], reason=reason, encoder=self.encoder.name,
                               fusion=self.closer.fusion.variant, vision_only=self.encoder.vision_only,
                               start_lag_wall_ms=round(lag_ms, 3))
        self.closer.rows.append(row)
        append_line(self.out / FRAMES_FILE, row)
        self._put_stats(index, "ego", {"skipped": 1.0})

    def close(self) -> None:
        self.encoding.shutdown()
        if self.viz is not None:
            self.viz.close()


def launcher_end_check(verifier: protocol.Verifier | None) -> Callable[[bytes], bool]:
    """Whether a message on ``stats/launcher`` is the launcher's end of the run, verified with ``verifier`` (one of
    its own: the inbox's counts each message's stream once)."""

    def is_end(payload: bytes) -> bool:
        try:
            message = protocol.decode(payload, verifier=verifier)
        except protocol.ProtocolError as exc:  # the inbox, which gets it too, counts it among the drops
            log.debug("not the launcher's end of the run: %s", exc)
            return False
        return isinstance(message, protocol.Stats) and message.agent == protocol.LAUNCHER_ID and message.role == END_ROLE

    return is_end


def zenoh_lease_s(zenoh_config) -> float | None:
    """Zenoh's lease of this process's sessions (``transport/link/tx/lease``, ms: 10 s unless a --zenoh-config file
    sets it): a peer that hears nothing from it for that long counts it gone."""
    try:
        return float(json.loads(zenoh_config.get_json("transport/link/tx/lease"))) / 1000
    except (ValueError, TypeError, AttributeError):
        return None


def session_lost_line(cav: str, *, lost_at: float, pauses: PauseWatch, lease_s: float | None) -> str:
    """The one line an agent whose session lost its router ends with: what happened, and the likely cause."""
    lease = f"Zenoh's lease ({lease_s:g} s)" if lease_s is not None else "Zenoh's lease"
    paused = pauses.pause_before(lost_at)
    if paused is None:
        return (f"agent {cav}: its session to the Zenoh router was lost (the router stopped, or nothing came over the "
                f"link for longer than {lease}), so it stops (exit code {SESSION_LOST_EXIT})")
    return (f"agent {cav}: its session to the Zenoh router was lost, probably because this agent was paused for "
            f"{paused:.1f} s (SIGSTOP, a debugger), longer than {lease}: the run has counted it gone and what it "
            f"would have put meanwhile is lost, so it stops (exit code {SESSION_LOST_EXIT})")


def run_agent(config: RunConfig, setup: AgentSetup, zenoh_config) -> int:
    agent = None
    stopping = False  # SIGTERM, SIGINT or SIGHUP: before the agent exists too (waiting for the router, models)
    stopped_by = 0
    pauses = PauseWatch().start()  # what a lost session is explained by (a pause past Zenoh's lease)

    def on_signal(signum, _frame):
        nonlocal stopping, stopped_by
        stopping, stopped_by = True, signum
        if agent is not None:
            agent.stop = True

    for sig in STOP_SIGNALS:
        signal.signal(sig, on_signal)
    # The launcher starts the broker and its agents together: wait here for the router to listen.
    if config.connect:
        log.info("agent %s: waiting for the router to listen on %s", setup.cav, ", ".join(config.connect))
        try:
            listening = wait_until_listening(config.connect, timeout_s=ROUTER_WAIT_S,
                                             gave_up=lambda: "stopped" if stopping else None)
        except ZenohConfigError:
            return 128 + stopped_by if stopped_by else 0  # stopped while it waited: a stop, not a normal end
        if not listening:
            raise AgentError(f"agent {setup.cav}: no Zenoh router listens on {', '.join(config.connect)} "
                             f"after {ROUTER_WAIT_S:.0f} s")
    with Bus(zenoh_config, run=setup.run_id) as bus:
        # from the session's start, before the models load: a run that ends meanwhile ends this agent too
        bus.watch_link()
        bus.watch_launcher(LauncherWatch(is_end=launcher_end_check(load_keys(config, setup)[1])))
        try:
            agent = VehicleAgent(config, setup, bus, pauses=pauses)
            agent.stop = stopping
            return agent.run()
        except Exception as exc:
            if isinstance(exc, AgentError) and agent is not None and agent.stop:
                # stopped before its last frame: 128 + the signal, as a shell reports it, so the launcher
                # records a departure (a sender) or a failure (an ego), never a normal end
                log.warning("agent %s stopped by %s before its last frame", setup.cav, signal.Signals(stopped_by).name)
                return 128 + stopped_by
            # what failed after the session lost its router, but for a run that ended first (the launcher's
            # departure), failed of that: a wait, a put, Zenoh's own error
            if not isinstance(exc, SessionLost) and (bus.link_lost_at is None or isinstance(exc, VogsCpError)):
                raise
            log.debug("agent %s: after the session was lost: %r", setup.cav, exc)
            log.error("%s", session_lost_line(setup.cav, lost_at=bus.link_lost_at, pauses=pauses,
                                              lease_s=zenoh_lease_s(zenoh_config)))
            return SESSION_LOST_EXIT
        finally:
            pauses.stop()
            if agent is not None:
                agent.close()
                write_final_counts(config.out, setup.cav, dropped=agent.inbox.dropped,
                                   late_control=agent.inbox.late_control)
