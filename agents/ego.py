"""The ego role's per-frame work, free of Zenoh: classify what arrived, fuse, splat, score, log a row.

The agent process hands a closed frame to `EgoFrameCloser.close`: its own Gaussians, the raw
packets that arrived for the frame and the broker's outcomes; it gets back one `frames.jsonl` row.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from vogs_cp import protocol
from vogs_cp.agents.fusion import zero_shot
from vogs_cp_core import Gaussians, VoxelGrid, transform_gaussians
from vogs_cp_core.metrics import OccupancyMetric
from vogs_cp_core.splat import EmptyGaussian, labels_of_sums, splat, splat_labels

STATUSES = ("fused", "late", "lost", "rejected", "out_of_range")


@dataclass(frozen=True)
class ArrivedPacket:
    sender: str
    seq: int
    data: bytes
    latency_ms: float | None = None  # measured on the wall clock (real-time clock only)


@dataclass
class _Held:
    """A late packet kept for the next frame (latency compensation)."""

    sender: str
    frame: int
    n_bytes: int
    ego_pose: torch.Tensor  # [4, 4] the ego's world pose at the packet's frame
    gaussians: Gaussians


def _scores(metric: OccupancyMetric) -> tuple[float | None, float | None]:
    result = metric.compute()
    iou, miou = result["iou"], result["miou"]
    clean = lambda v: None if v is None or (isinstance(v, float) and math.isnan(v)) else round(float(v), 6)  # noqa: E731
    return clean(iou), clean(miou)


@dataclass
class EgoFrameCloser:
    ego: str
    grid: VoxelGrid
    fuse: Callable[[Gaussians, list[Gaussians]], Gaussians]
    deadline_ms: float = 100.0
    latency_compensation: bool = False
    verifier: object | None = None
    comm_range_m: float = 70.0
    collab: OccupancyMetric = field(default_factory=OccupancyMetric)
    single: OccupancyMetric = field(default_factory=OccupancyMetric)
    ego_gt: OccupancyMetric = field(default_factory=OccupancyMetric)
    status_counts: Counter = field(default_factory=Counter)
    reject_reasons: Counter = field(default_factory=Counter)
    lost_reasons: Counter = field(default_factory=Counter)
    message_bytes: list[int] = field(default_factory=list)
    message_gaussians: list[int] = field(default_factory=list)
    _held: list[_Held] = field(default_factory=list)
    # What the last closed frame held, for the viewer: sender -> Gaussians fused, the fused set, labels.
    last_received: dict[str, Gaussians] = field(default_factory=dict)
    last_fused: Gaussians | None = None
    last_labels: torch.Tensor | None = None

    def warm_up(self) -> None:
        """Load the compiled splat and metric kernels now, not inside the first frame."""
        g = Gaussians(torch.zeros(1, 3), torch.full((1, 3), 0.5), torch.tensor([[1.0, 0, 0, 0]]), torch.ones(1),
                      torch.ones(1, 13))
        tiny = VoxelGrid((-1, -1, -1), (1, 1, 1), (2, 2, 2))
        _, labels = splat_labels(g, tiny, empty=EmptyGaussian(weight=1.0), stacked_with=g)
        OccupancyMetric().update(labels, labels)

    def sums(self, gaussians: Gaussians, radius_sigmas: float) -> torch.Tensor:
        """The additive splat sums [X, Y, Z, 13] of a set (no empty Gaussian). close() needs those of the
        ego's own Gaussians, which an agent may compute ahead (they do not depend on what arrives)."""
        with torch.no_grad():
            return splat(gaussians, self.grid, radius_sigmas=radius_sigmas)

    def close(
        self,
        *,
        frame: int,
        t_capture_ns: int,
        ego_pose: torch.Tensor,  # [4, 4] the ego's own (possibly noisy) world pose
        own: Gaussians,
        empty_weight: float,
        radius_sigmas: float = 3.0,
        arrived: list[ArrivedPacket],
        outcomes: list | None,  # protocol.LinkOutcome of the broker's flush; None if it did not come
        peer_poses: dict[str, torch.Tensor],  # sender -> [4, 4] world pose from its frame-t beacon
        gt_collab: torch.Tensor,  # uint8 [X, Y, Z]
        gt_ego: torch.Tensor,  # uint8 [X, Y, Z]
        own_sums: torch.Tensor | None = None,  # self.sums(own, radius_sigmas), if computed already
    ) -> dict:
        timings: dict[str, float] = {}
        tic = time.perf_counter()
        rx, by_sender = self._classify(frame, ego_pose, arrived, outcomes, peer_poses)
        held_now = self._take_held(frame, ego_pose)
        received = list(by_sender.values()) + [g for _, g in held_now]
        for held, moved in held_now:
            rx.append({"sender": held.sender, "bytes": held.n_bytes, "n_gaussians": len(moved), "latency_ms": None,
                       "status": "fused", "from_frame": held.frame})
        timings["decode_wall_ms"] = (time.perf_counter() - tic) * 1e3

        tic = time.perf_counter()
        fused = self.fuse(own, received) if received else own
        timings["fuse_wall_ms"] = (time.perf_counter() - tic) * 1e3

        tic = time.perf_counter()
        empty = EmptyGaussian(weight=empty_weight)
        if own_sums is None:
            own_sums = self.sums(own, radius_sigmas)
        if fused is own:
            labels_single, _ = labels_of_sums(own_sums, self.grid, empty=empty)
            labels_fused = labels_single
        elif self.fuse is zero_shot:
            # Splatting is additive and stacking keeps every Gaussian: the stacked scene's labels come
            # from the ego's sums plus the received ones'.
            extra = self.sums(Gaussians.cat(received), radius_sigmas)
            labels_single, labels_fused = labels_of_sums(own_sums, self.grid, empty=empty, extra=extra)
        else:
            labels_single, _ = labels_of_sums(own_sums, self.grid, empty=empty)
            labels_fused, _ = splat_labels(fused, self.grid, empty=empty, radius_sigmas=radius_sigmas)
        timings["splat_wall_ms"] = (time.perf_counter() - tic) * 1e3
        self.last_received, self.last_fused, self.last_labels = by_sender, fused, labels_fused

        tic = time.perf_counter()
        scores = {}
        for name, pred, gt, total in (
            ("", labels_fused, gt_collab, self.collab),
            ("_single", labels_single, gt_collab, self.single),
            ("_ego_gt", labels_fused, gt_ego, self.ego_gt),
        ):
            frame_metric = OccupancyMetric()
            frame_metric.update(pred, gt)
            total.merge(frame_metric)
            scores[f"iou{name}"], scores[f"miou{name}"] = _scores(frame_metric)
        timings["score_wall_ms"] = (time.perf_counter() - tic) * 1e3

        for entry in rx:
            self.status_counts[entry["status"]] += 1
        return {
            "frame": frame,
            "t_capture_ns": int(t_capture_ns),
            "ego": self.ego,
            "rx": rx,
            "rx_bytes": sum(e["bytes"] for e in rx if e["status"] == "fused"),
            "n_gaussians_ego": len(own),
            "n_gaussians_fused": len(fused),
            **scores,
            **timings,
        }

    def _classify(self, frame, ego_pose, arrived, outcomes, peer_poses):
        by_key = {(p.sender, p.seq): p for p in arrived}
        rx: list[dict] = []
        received: dict[str, Gaussians] = {}
        seen_senders: set[str] = set()
        realtime_missing = outcomes is None
        if outcomes is None:  # real-time clock, flush not there by the deadline
            outcomes = [protocol.LinkOutcome(p.sender, p.seq, len(p.data), "delivered", "", p.latency_ms or 0.0)
                        for p in arrived]
        for out in sorted(outcomes, key=lambda o: (o.sender, o.seq)):
            seen_senders.add(out.sender)
            entry = {"sender": out.sender, "bytes": int(out.bytes), "n_gaussians": None,
                     "latency_ms": round(float(out.latency_ms), 6) if out.latency_ms is not None else None,
                     "status": "lost"}
            rx.append(entry)
            if out.status != "delivered":
                self.lost_reasons[out.reason or "loss"] += 1
                entry["reason"] = out.reason or "loss"
                continue
            packet = by_key.pop((out.sender, out.seq), None)
            if packet is None:
                self.lost_reasons["missing"] += 1
                entry["reason"] = "missing"
                continue
            entry["bytes"] = len(packet.data)
            if packet.latency_ms is not None:  # real-time clock: the wall clock's word, not the model's
                entry["latency_ms"] = round(float(packet.latency_ms), 6)
            try:
                message = protocol.decode(packet.data, verifier=self.verifier)
                if not isinstance(message, protocol.GaussianPacket) or message.receiver != self.ego:
                    raise protocol.ProtocolError("not a Gaussian packet for this ego", reason="wrong_receiver")
            except protocol.ProtocolError as exc:
                entry["status"], entry["reason"] = "rejected", exc.reason
                self.reject_reasons[exc.reason] += 1
                continue
            entry["n_gaussians"] = len(message.gaussians)
            self.message_bytes.append(len(packet.data))
            self.message_gaussians.append(len(message.gaussians))
            if entry["latency_ms"] is not None and entry["latency_ms"] > self.deadline_ms:
                entry["status"] = "late"
                if self.latency_compensation:
                    self._held.append(_Held(out.sender, frame, len(packet.data), ego_pose.clone(), message.gaussians))
                continue
            entry["status"] = "fused"
            received[out.sender] = message.gaussians
        for sender, pose in sorted(peer_poses.items()):
            if sender in seen_senders or sender == self.ego:
                continue
            distance = float(torch.linalg.norm(pose[:2, 3] - ego_pose[:2, 3]))
            if distance > self.comm_range_m:
                rx.append({"sender": sender, "bytes": 0, "n_gaussians": 0, "latency_ms": None,
                           "status": "out_of_range", "distance_m": round(distance, 3)})
            elif realtime_missing:
                # Real-time clock: in range, but nothing had arrived by the deadline.
                rx.append({"sender": sender, "bytes": 0, "n_gaussians": None, "latency_ms": None,
                           "status": "late", "reason": "deadline"})
        return rx, received

    def hold_late_arrival(self, *, frame: int, ego_pose: torch.Tensor, packet: ArrivedPacket) -> None:
        """A packet of an already closed frame (real-time clock): kept for the next frame when
        latency compensation is on, dropped otherwise; counted as late either way."""
        self.status_counts["late_after_close"] += 1
        if not self.latency_compensation:
            return
        try:
            message = protocol.decode(packet.data, verifier=self.verifier)
        except protocol.ProtocolError as exc:
            self.reject_reasons[exc.reason] += 1
            return
        if isinstance(message, protocol.GaussianPacket):
            self._held.append(_Held(packet.sender, frame, len(packet.data), ego_pose.clone(), message.gaussians))

    def _take_held(self, frame: int, ego_pose: torch.Tensor):
        """Late packets of the previous frame, moved from the ego's old frame into its current one."""
        ready = [h for h in self._held if h.frame == frame - 1]
        self._held = [h for h in self._held if h.frame >= frame]
        out = []
        for h in ready:
            motion = torch.linalg.inv(ego_pose.double()) @ h.ego_pose.double()
            out.append((h, transform_gaussians(h.gaussians, motion)))
        return out

    def summary(self) -> dict:
        collab, single = self.collab.compute(), self.single.compute()
        n = len(self.message_bytes)
        return {
            "iou": collab["iou"],
            "miou": collab["miou"],
            "iou_single": single["iou"],
            "miou_single": single["miou"],
            "per_class": collab["per_class"],
            "per_class_single": single["per_class"],
            "bev": collab.get("bev"),
            "absent_classes": collab.get("absent"),
            **{f"{k}_ego_gt": v for k, v in self.ego_gt.compute().items() if k in ("iou", "miou")},
            "mean_bytes_per_message": (sum(self.message_bytes) / n) if n else 0.0,
            "mean_gaussians_per_message": (sum(self.message_gaussians) / n) if n else 0.0,
            "packets_by_status": {s: int(self.status_counts.get(s, 0)) for s in STATUSES},
            "rejected_by_reason": dict(self.reject_reasons),
            "lost_by_reason": dict(self.lost_reasons),
        }
