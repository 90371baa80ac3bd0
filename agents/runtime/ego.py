"""The ego role's per-frame work, free of Zenoh: classify what arrived, fuse, splat, score, make the row.

The vehicle hands a closed frame to ``EgoFrameCloser.close``: its own Gaussians, the raw packets that
arrived for the frame and the broker's outcomes; it gets back the frame's ``FrameRow``. The closer
keeps the run's totals (metrics, rows) for the ego's part of the summary (``part``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from vogs_cp import protocol
from vogs_cp.agents.records import EgoPart, FrameRow, FrameStatus, PacketStatus, RxEntry, RxTotals, Scores
from vogs_cp.agents.runtime.inbox import ArrivedPacket
from vogs_cp.agents.runtime.models import Fused, Fusion
from vogs_cp.agents.runtime.sender import planar_distance_m
from vogs_cp.scenarios.opv2v import COMM_RANGE_M
from vogs_cp_core import Gaussians, VoxelGrid, transform_gaussians
from vogs_cp_core.gaussians import NUM_CLASSES
from vogs_cp_core.metrics import OccupancyMetric
from vogs_cp_core.splatting import EmptyGaussian, labels_of_sums, splat, splat_labels


@dataclass(frozen=True)
class OwnFrame:
    """The ego's own side of a frame, known before anything arrives."""

    gaussians: Gaussians  # in the ego's LiDAR frame
    empty_weight: float  # of the empty Gaussian the encoder was trained with
    radius_sigmas: float  # the splat truncation the encoder was trained with
    sums: torch.Tensor | None = None  # EgoFrameCloser.sums(gaussians, radius_sigmas), if computed ahead
    encode_wall_ms: float = 0.0
    own_splat_wall_ms: float = 0.0
    vision_only: bool = False  # the Gaussians came from the cameras alone
    fallback: bool = False  # made by the fallback encoder (--fallback): the fallback's fusion fuses them


@dataclass(frozen=True)
class Arrivals:
    """What arrived for a frame and the broker's word on it."""

    packets: list[ArrivedPacket]  # verified, addressed to this ego
    outcomes: list[protocol.LinkOutcome] | None  # the broker's flush; None: not there by the deadline
    peer_poses: dict[str, torch.Tensor]  # sender -> [4, 4] world pose from its beacon of the frame
    peers: tuple[str, ...] = ()  # every other agent of the run: each gets an entry
    departed: frozenset[str] = frozenset()  # peers whose liveliness token vanished
    skipped: frozenset[str] = frozenset()  # peers that said they skipped the frame (real-time clock)
    rejected: dict[tuple[str, int], str] = field(default_factory=dict)  # (sender, seq) -> why its copies failed


@dataclass
class _Held:
    """A late packet kept for the next frame (latency compensation)."""

    sender: str
    frame: int
    n_bytes: int
    ego_pose: torch.Tensor  # [4, 4] the ego's world pose at the packet's frame
    gaussians: Gaussians


def warm_up_scoring() -> None:
    """Compile (or load from numba's cache) the splat and metric kernels an ego's frame runs."""
    g = Gaussians(torch.zeros(1, 3), torch.full((1, 3), 0.5), torch.tensor([[1.0, 0, 0, 0]]), torch.ones(1),
                  torch.ones(1, NUM_CLASSES))
    tiny = VoxelGrid((-1, -1, -1), (1, 1, 1), (2, 2, 2))
    _, labels = splat_labels(g, tiny, empty=EmptyGaussian(weight=1.0), stacked_with=g)
    OccupancyMetric().update(labels, labels)


def warm_up_sets(grid: VoxelGrid, n: int = 512, *, seed: int = 0) -> tuple[Gaussians, Gaussians]:
    """An own set of n Gaussians spread over the grid and a received one, half of it beside the own
    Gaussians (within the fusion's radius) and half anywhere: what a warm-up fuses and splats."""
    gen = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(grid.range_min), torch.tensor(grid.range_max)

    def spread(means: torch.Tensor) -> Gaussians:
        m = len(means)
        rotations = torch.nn.functional.normalize(torch.randn(m, 4, generator=gen), dim=-1)
        return Gaussians(means, 0.2 + 0.6 * torch.rand(m, 3, generator=gen), rotations,
                         torch.rand(m, generator=gen), torch.softmax(torch.randn(m, NUM_CLASSES, generator=gen), dim=-1))

    own_means = lo + torch.rand(n, 3, generator=gen) * (hi - lo)
    near = own_means[: n // 2] + 0.1 * torch.randn(n // 2, 3, generator=gen)
    far = lo + torch.rand(n - n // 2, 3, generator=gen) * (hi - lo)
    return spread(own_means), spread(torch.cat((near, far)).clamp(lo, hi))


def _rounded(value: float | None) -> float | None:
    return None if value is None or (isinstance(value, float) and math.isnan(value)) else round(float(value), 6)


def _scores(metric: OccupancyMetric) -> tuple[float | None, float | None]:
    result = metric.compute()
    return _rounded(result["iou"]), _rounded(result["miou"])


@dataclass
class EgoFrameCloser:
    ego: str
    grid: VoxelGrid
    fusion: Fusion
    encoder: str = "oracle"  # the name of the encoder that made the ego's Gaussians, for the rows
    deadline_ms: float = 100.0
    latency_compensation: bool = False
    comm_range_m: float = COMM_RANGE_M
    fallback_fusion: Fusion | None = None  # the fallback checkpoint's, for own Gaussians it made (--fallback)
    collab: OccupancyMetric = field(default_factory=OccupancyMetric)
    single: OccupancyMetric = field(default_factory=OccupancyMetric)
    ego_gt: OccupancyMetric = field(default_factory=OccupancyMetric)
    rows: list[FrameRow] = field(default_factory=list)
    _held: list[_Held] = field(default_factory=list)
    # What the last closed frame held, for the viewer: sender -> Gaussians fused, the fused set, labels.
    last_received: dict[str, Gaussians] = field(default_factory=dict)
    last_fused: Gaussians | None = None
    last_labels: torch.Tensor | None = None

    def warm_up(self) -> None:
        """Load the compiled splat, metric and neighbour-search kernels, then run one frame's fusion and
        splat on synthetic sets over the whole grid, now, not inside the first frame (torch builds its
        kernels and the allocator its blocks on a first call)."""
        warm_up_scoring()
        self.fusion.warm_up()
        own, received = warm_up_sets(self.grid)
        with torch.no_grad():
            for fusion in filter(None, (self.fusion, self.fallback_fusion)):
                self._labels(OwnFrame(own, empty_weight=1.0, radius_sigmas=3.0), fusion(own, [received]))

    def sums(self, gaussians: Gaussians, radius_sigmas: float) -> torch.Tensor:
        """The additive splat sums [X, Y, Z, NUM_CLASSES] of a set (no empty Gaussian). close() needs those of the
        ego's own Gaussians, which a vehicle may compute ahead (they do not depend on what arrives)."""
        with torch.no_grad():
            return splat(gaussians, self.grid, radius_sigmas=radius_sigmas)

    def close(self, *, frame: int, timestamp: str, t_capture_ns: int, ego_pose: torch.Tensor, own: OwnFrame,
              arrivals: Arrivals, gt_collab: torch.Tensor, gt_ego: torch.Tensor,
              start_lag_wall_ms: float = 0.0, between: Callable[[], None] | None = None) -> FrameRow:
        """One frame's row. ego_pose: [4, 4] the ego's own (possibly noisy) world pose; gt_*: uint8 [X, Y, Z];
        between: called after the fusion and after the splat (the real-time clock's encode stage: a frame
        captured meanwhile goes to the encoder worker then, not once the whole close is done)."""
        between = between or (lambda: None)
        tic = time.perf_counter()
        rx, by_sender = self._classify(frame, ego_pose, arrivals)
        held_now = self._take_held(frame, ego_pose)
        received = list(by_sender.values()) + [g for _, g in held_now]
        rx += [RxEntry(h.sender, h.n_bytes, len(moved), None, PacketStatus.FUSED, from_frame=h.frame)
               for h, moved in held_now]
        decode_ms = (time.perf_counter() - tic) * 1e3

        tic = time.perf_counter()
        fuse = self.fallback_fusion if own.fallback and self.fallback_fusion is not None else self.fusion
        fusion = fuse(own.gaussians, received)
        fused = fusion.gaussians
        fuse_ms = (time.perf_counter() - tic) * 1e3
        between()

        tic = time.perf_counter()
        labels_single, labels_fused = self._labels(own, fusion)
        splat_ms = (time.perf_counter() - tic) * 1e3
        between()
        self.last_received, self.last_fused, self.last_labels = by_sender, fused, labels_fused

        tic = time.perf_counter()
        (iou, miou), (iou_s, miou_s), (iou_e, miou_e) = (
            self._score(pred, gt, total) for pred, gt, total in (
                (labels_fused, gt_collab, self.collab), (labels_single, gt_collab, self.single),
                (labels_fused, gt_ego, self.ego_gt)))
        score_ms = (time.perf_counter() - tic) * 1e3

        row = FrameRow(
            frame=frame, t_capture_ns=int(t_capture_ns), ego=self.ego, timestamp=timestamp, status=FrameStatus.SCORED,
            encoder=self.encoder, fusion=self.fusion.variant, vision_only=own.vision_only, rx=tuple(rx),
            rx_bytes=sum(e.bytes for e in rx if e.status == PacketStatus.FUSED),
            n_gaussians_ego=len(own.gaussians), n_gaussians_fused=len(fused),
            iou=iou, miou=miou, iou_single=iou_s, miou_single=miou_s, iou_ego_gt=iou_e, miou_ego_gt=miou_e,
            encode_wall_ms=round(own.encode_wall_ms, 3), own_splat_wall_ms=round(own.own_splat_wall_ms, 3),
            decode_wall_ms=decode_ms, fuse_wall_ms=fuse_ms, splat_wall_ms=splat_ms, score_wall_ms=score_ms,
            start_lag_wall_ms=round(start_lag_wall_ms, 3), fallback=own.fallback or None,
        )
        self.rows.append(row)
        return row

    def _labels(self, own: OwnFrame, fusion: Fused) -> tuple[torch.Tensor, torch.Tensor]:
        """(labels of the ego alone, labels of the fused scene), uint8 [X, Y, Z].

        Splatting is additive: the fused scene's sums are the ego's own (computed ahead, they do not
        depend on what arrives) plus those of what the fusion added, minus those of the own Gaussians it
        changed. Stacking changes none, so its sums are exactly own + received; the learned fusion
        changes the ego Gaussians with a neighbour (a seventh to two fifths of them in the default
        scenario), so it splats those twice instead of the whole fused set once, while that is less
        work (twice the changed ones fewer than the own set). Same labels to the voxel on the default
        run's 20 frames (floating-point sums in another order could split a tie differently).
        """
        empty = EmptyGaussian(weight=own.empty_weight)
        own_sums = own.sums if own.sums is not None else self.sums(own.gaussians, own.radius_sigmas)
        if fusion.gaussians is own.gaussians:
            labels_single, _ = labels_of_sums(own_sums, self.grid, empty=empty)
            return labels_single, labels_single
        replaced = fusion.replaced()
        if replaced is not None and 2 * len(replaced) >= len(own.gaussians):  # the whole set splats faster
            labels_single, _ = labels_of_sums(own_sums, self.grid, empty=empty)
            labels_fused, _ = splat_labels(fusion.gaussians, self.grid, empty=empty, radius_sigmas=own.radius_sigmas)
            return labels_single, labels_fused
        extra = self.sums(fusion.added(), own.radius_sigmas)
        less = None if replaced is None else self.sums(replaced, own.radius_sigmas)  # subtracted in the label pass
        labels_single, labels_fused = labels_of_sums(own_sums, self.grid, empty=empty, extra=extra, less=less)
        return labels_single, labels_fused

    @staticmethod
    def _score(pred: torch.Tensor, gt: torch.Tensor, total: OccupancyMetric) -> tuple[float | None, float | None]:
        frame_metric = OccupancyMetric()
        frame_metric.update(pred, gt)
        total.merge(frame_metric)
        return _scores(frame_metric)

    def _classify(self, frame: int, ego_pose: torch.Tensor,
                  arrivals: Arrivals) -> tuple[list[RxEntry], dict[str, Gaussians]]:
        """One entry per packet the broker reported (or, without a flush, that arrived), then one per
        peer that sent nothing (``_absent``)."""
        by_key = {(p.sender, p.seq): p for p in arrivals.packets}
        outcomes = arrivals.outcomes
        if outcomes is None:  # real-time clock, flush not there by the deadline
            outcomes = [protocol.LinkOutcome(p.sender, p.seq, p.n_bytes, "delivered", "", p.latency_ms or 0.0)
                        for p in arrivals.packets]
            outcomes += [protocol.LinkOutcome(s, q, 0, "delivered", "", 0.0) for s, q in arrivals.rejected
                         if all((p.sender, p.seq) != (s, q) for p in arrivals.packets)]
        rx: list[RxEntry] = []
        received: dict[str, Gaussians] = {}
        for out in sorted(outcomes, key=lambda o: (o.sender, o.seq)):
            packet = by_key.pop((out.sender, out.seq), None)
            entry, gaussians = self._entry(frame, ego_pose, out, packet, arrivals.rejected.get((out.sender, out.seq)))
            rx.append(entry)
            if gaussians is not None:
                received[out.sender] = gaussians
        reported = {o.sender for o in outcomes}
        peers = sorted((set(arrivals.peers) | set(arrivals.peer_poses)) - reported - {self.ego})
        rx += [e for e in (self._absent(p, ego_pose, arrivals) for p in peers) if e is not None]
        return rx, received

    def _absent(self, sender: str, ego_pose: torch.Tensor, arrivals: Arrivals) -> RxEntry | None:
        """The entry of a peer with no packet in the frame: out of range; late (real-time clock: it sent,
        nothing arrived by the deadline); or missing, with why (departed, skipped, no beacon, no packet)."""
        pose = arrivals.peer_poses.get(sender)
        if pose is not None and (distance := planar_distance_m(pose, ego_pose)) > self.comm_range_m:
            return RxEntry(sender, 0, 0, None, PacketStatus.OUT_OF_RANGE, distance_m=round(distance, 3))
        if sender in arrivals.departed:
            return RxEntry(sender, 0, None, None, PacketStatus.MISSING, reason="departed")
        if sender in arrivals.skipped:
            return RxEntry(sender, 0, None, None, PacketStatus.MISSING, reason="skipped")
        if pose is None:
            return RxEntry(sender, 0, None, None, PacketStatus.MISSING, reason="no_beacon")
        if arrivals.outcomes is None:  # real-time clock: in range, but nothing had arrived by the deadline
            return RxEntry(sender, 0, None, None, PacketStatus.LATE, reason="deadline")
        return RxEntry(sender, 0, None, None, PacketStatus.MISSING, reason="no_packet")

    def _entry(self, frame: int, ego_pose: torch.Tensor, out: protocol.LinkOutcome, packet: ArrivedPacket | None,
               rejected: str | None) -> tuple[RxEntry, Gaussians | None]:
        """One packet's entry, and its Gaussians when they are to be fused. ``rejected``: why the copies
        that arrived under this packet's (sender, seq) failed to decode or verify, when none passed."""
        latency = round(float(out.latency_ms), 6) if out.latency_ms is not None else None
        if out.status != "delivered":
            return RxEntry(out.sender, int(out.bytes), None, latency, PacketStatus.LOST, out.reason or "loss"), None
        if packet is None:
            status, reason = (PacketStatus.REJECTED, rejected) if rejected else (PacketStatus.LOST, "missing")
            return RxEntry(out.sender, int(out.bytes), None, latency, status, reason), None
        n_bytes, message = packet.n_bytes, packet.message
        if packet.latency_ms is not None:  # real-time clock: the wall clock's word, not the model's
            latency = round(float(packet.latency_ms), 6)
        n = len(message.gaussians)
        if latency is not None and latency > self.deadline_ms:
            if self.latency_compensation:
                self._held.append(_Held(out.sender, frame, n_bytes, ego_pose.clone(), message.gaussians))
            return RxEntry(out.sender, n_bytes, n, latency, PacketStatus.LATE), None
        return RxEntry(out.sender, n_bytes, n, latency, PacketStatus.FUSED), message.gaussians

    def hold_late_arrival(self, *, frame: int, ego_pose: torch.Tensor, packet: ArrivedPacket) -> None:
        """A packet of an already closed frame (real-time clock): kept for the next frame when latency
        compensation is on, dropped otherwise."""
        if self.latency_compensation:
            self._held.append(_Held(packet.sender, frame, packet.n_bytes, ego_pose.clone(), packet.message.gaussians))

    def _take_held(self, frame: int, ego_pose: torch.Tensor) -> list[tuple[_Held, Gaussians]]:
        """Late packets of the previous frame, moved from the ego's old frame into its current one."""
        ready = [h for h in self._held if h.frame == frame - 1]
        self._held = [h for h in self._held if h.frame >= frame]
        out = []
        for h in ready:
            motion = torch.linalg.inv(ego_pose.double()) @ h.ego_pose.double()
            out.append((h, transform_gaussians(h.gaussians, motion)))
        return out

    def part(self) -> EgoPart:
        """What this ego accumulated over the run (messages its inbox refused are counted there, not here)."""
        collab, single = Scores.of(self.collab.compute()), Scores.of(self.single.compute())
        ego_gt = Scores.of(self.ego_gt.compute())
        totals = RxTotals.of_rows(self.rows)
        return EgoPart(**EgoPart.fields_of(collab, single, totals), ego=self.ego, iou_ego_gt=ego_gt.iou,
                       miou_ego_gt=ego_gt.miou,
                       metric_state={"collab": self.collab.state_dict(), "single": self.single.state_dict()})
