"""The sending side of a vehicle, without Zenoh: its beacon, and one packet per receiver.

A packet for receiver i (docs/DESIGN.md, "Data flow"): nothing beyond the communication range; else
the sender's Gaussians moved into i's frame with T_ij from the two beacon poses, culled to i's ROI,
selected to fit the allowance i granted (if any), encoded with the run's codec and signed.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field

import numpy as np
import torch

from vogs_cp import protocol
from vogs_cp.agents.records import TxRecord
from vogs_cp.agents.runtime.pacing import capture_time_ns
from vogs_cp_core import (
    Gaussians,
    VoxelGrid,
    cull_to_roi,
    reaching_roi,
    relative_transform,
    transform_gaussians,
)
from vogs_cp_core.gaussians import NUM_CLASSES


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


def beacon_pose(beacon: protocol.PoseBeacon) -> torch.Tensor:
    """The [4, 4] float64 world pose a beacon claims."""
    return torch.tensor(np.array(beacon.pose), dtype=torch.float64)


def planar_distance_m(a: torch.Tensor, b: torch.Tensor) -> float:
    """2-D distance between the positions of two [4, 4] poses, as OpenCOOD measures communication range."""
    return float(torch.linalg.norm(a[:2, 3] - b[:2, 3]))


@dataclass(frozen=True)
class Outgoing:
    """One packet ready to publish on ``tx/<sender>/<receiver>``, and its line of tx.jsonl."""

    receiver: str
    data: bytes
    record: TxRecord


@dataclass
class Sender:
    cav: str
    grid: VoxelGrid  # this vehicle's ROI is its grid
    codec: protocol.CodecSpec
    selection: str
    seed: int
    comm_range_m: float
    pose_noise: tuple[float, float]  # sigma in m (x, y) and degrees (yaw)
    signer: protocol.Signer | None = None
    # the receivers' cameras (the view policies, protocol.VIEW_POLICIES): the same mounting on every CAV
    receiver_view: protocol.ReceiverView | None = None
    capture_ns: tuple[int, ...] = ()  # the scenario's capture time of each frame (pacing.capture_time_ns)
    codec_options: dict | None = field(init=False, default=None)  # every option of the codec (tx.jsonl), None: none

    def __post_init__(self) -> None:
        self.codec_options = self.codec.resolved() or None

    def beacon(self, frame: int, true_pose: torch.Tensor, allowance: dict[str, int]) -> protocol.PoseBeacon:
        """This vehicle's beacon of ``frame``: the pose it believes it has (``noisy_pose``), its ROI, and
        for an ego the byte allowance of each sender."""
        sigma_m, sigma_deg = self.pose_noise
        pose = noisy_pose(true_pose, sigma_m=sigma_m, sigma_deg=sigma_deg, seed=self.seed, cav=self.cav, frame=frame)
        return protocol.PoseBeacon(self.cav, frame, capture_time_ns(frame, self.capture_ns), pose.numpy(),
                                   self.grid.range_min, self.grid.range_max, allowance)

    def warm_up(self) -> None:
        """Load the run's codec (its compiled kernels, about a second of CPU) and sign and check one small
        packet now, not in the first frame's."""
        g = Gaussians(torch.zeros(2, 3), torch.full((2, 3), 0.5), torch.tensor([[1.0, 0, 0, 0]] * 2),
                      torch.full((2,), 0.5), torch.full((2, NUM_CLASSES), 1.0 / NUM_CLASSES))
        packet = protocol.GaussianPacket(sender=self.cav, receiver=self.cav, frame=0, seq=0, t_capture_ns=0,
                                         sender_pose=np.eye(4), roi_min=tuple(self.grid.range_min),
                                         roi_max=tuple(self.grid.range_max), gaussians=g)
        protocol.decode(protocol.encode(packet, codec=self.codec, signer=self.signer))

    def in_range(self, pose: torch.Tensor, receiver: protocol.PoseBeacon) -> bool:
        return planar_distance_m(beacon_pose(receiver), pose) <= self.comm_range_m

    def needed_anchors(self, pose: torch.Tensor, receivers: list[protocol.PoseBeacon], anchors: torch.Tensor,
                       reach_m: float) -> torch.Tensor:
        """Which of a staged encoder's anchors [P, 3] (this vehicle's LiDAR frame) can give a Gaussian
        that ``package`` sends to one of these receivers (their beacons): those that can reach the ROI of
        a receiver in range -> bool [P]."""
        needed = torch.zeros(len(anchors), dtype=torch.bool)
        for receiver in receivers:
            if self.in_range(pose, receiver):
                needed |= reaching_roi(anchors, reach_m, relative_transform(pose, beacon_pose(receiver)),
                                       receiver.roi_min, receiver.roi_max)
        return needed

    def package(self, frame: int, pose: torch.Tensor, gaussians: Gaussians,
                receiver: protocol.PoseBeacon) -> Outgoing | None:
        """The packet of ``frame`` for the receiver of ``receiver`` (its beacon), or None when out of range."""
        if not self.in_range(pose, receiver):
            return None
        moved = transform_gaussians(gaussians, relative_transform(pose, beacon_pose(receiver)))
        culled, _ = cull_to_roi(moved, receiver.roi_min, receiver.roi_max)
        n_in_roi = len(culled)
        allowance = receiver.allowance_bytes.get(self.cav)
        # One packet per receiver and frame: its sequence number is the frame's, so a restarted sender
        # (--rejoin) goes on where the receivers' replay windows expect it.
        fields = dict(sender=self.cav, receiver=receiver.sender, frame=frame, seq=frame,
                      t_capture_ns=capture_time_ns(frame, self.capture_ns), sender_pose=pose.numpy(),
                      roi_min=tuple(receiver.roi_min), roi_max=tuple(receiver.roi_max))
        if allowance is not None:  # the selection encodes the packet it chose: those bytes are sent
            chosen = protocol.select_for_budget(
                culled, int(allowance), fields, policy=self.selection, codec=self.codec, signer=self.signer,
                seed=self.seed + frame, receiver_view=self.receiver_view,
            )
            data, culled = chosen.data, chosen.gaussians
        else:
            data = protocol.encode(protocol.GaussianPacket(gaussians=culled, **fields), codec=self.codec,
                                   signer=self.signer)
        record = TxRecord(sender=self.cav, receiver=receiver.sender, frame=frame, seq=frame, bytes=len(data),
                          n_gaussians=len(culled), n_gaussians_in_roi=n_in_roi, codec=self.codec.name,
                          codec_options=self.codec_options)
        return Outgoing(receiver.sender, data, record)
