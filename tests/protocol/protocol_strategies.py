"""Shared builders and hypothesis strategies for the protocol tests (no fixtures: plain imports)."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import torch
from hypothesis import strategies as st

from vogs_cp.protocol import Clock, Flush, GaussianPacket, LinkOutcome, PoseBeacon, Stats
from vogs_cp_core import NUM_CLASSES, Gaussians, pose_to_matrix, random_quaternions

ROI_MIN = (-20.0, -20.0, -2.3)
ROI_MAX = (20.0, 20.0, 0.9)


def random_gaussians(
    n: int, *, seed: int = 0, roi_min=ROI_MIN, roi_max=ROI_MAX, scale_range=(0.01, 1.8), peaked: float = 3.0
) -> Gaussians:
    """n Gaussians inside the ROI: log-uniform scales, uniform rotations, softmax semantics."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(roi_min), torch.tensor(roi_max)
    means = lo + torch.rand(n, 3, generator=g) * (hi - lo)
    log_lo, log_hi = math.log(scale_range[0]), math.log(scale_range[1])
    scales = torch.exp(log_lo + torch.rand(n, 3, generator=g) * (log_hi - log_lo))
    rotations = random_quaternions(n, generator=g)
    opacities = torch.rand(n, generator=g)
    semantics = torch.softmax(torch.randn(n, NUM_CLASSES, generator=g) * peaked, dim=1)
    return Gaussians(means, scales, rotations, opacities, semantics)


def packet(gaussians: Gaussians, *, sender="641", receiver="650", frame=3, seq=7, t_capture_ns=300_000_000,
           roi_min=ROI_MIN, roi_max=ROI_MAX) -> GaussianPacket:  # fmt: skip
    pose = pose_to_matrix([10.0, -5.0, 1.5, 0.5, 30.0, -1.0]).numpy()
    return GaussianPacket(sender, receiver, frame, seq, t_capture_ns, pose, roi_min, roi_max, gaussians)


ids = st.from_regex(r"\A-?[A-Za-z0-9_.]{1,12}\Z")
counts = st.integers(0, (1 << 63) - 1)
slugs = st.from_regex(r"\A[a-z0-9_]{0,12}\Z")
finite = st.floats(-1e9, 1e9, allow_nan=False)
roi = st.tuples(
    st.tuples(*[st.floats(-100, 0, allow_nan=False)] * 3),
    st.tuples(*[st.floats(0.5, 100, allow_nan=False)] * 3),
)
poses = st.tuples(
    finite.map(lambda v: v % 1000), st.floats(-180, 180), st.floats(-180, 180), st.floats(-180, 180)
).map(lambda p: pose_to_matrix([p[0], -p[0], 1.0, p[1], p[2], p[3]]).numpy())

clocks = st.builds(Clock, counts, counts)
beacons = st.builds(
    lambda s, f, t, pose, r, allowance: PoseBeacon(s, f, t, pose, r[0], r[1], allowance),
    ids, counts, counts, poses, roi, st.dictionaries(ids, st.integers(0, 1 << 40), max_size=5),
)  # fmt: skip
outcomes = st.builds(
    LinkOutcome, ids, counts, st.integers(0, 1 << 40), slugs, slugs,
    st.one_of(st.none(), st.floats(0, 1e6, allow_nan=False)),
)  # fmt: skip
flushes = st.builds(
    lambda r, f, t, o: Flush(r, f, t, tuple(o)), ids, counts, counts, st.lists(outcomes, max_size=6)
)
stats = st.builds(
    Stats, ids, counts, slugs, st.dictionaries(st.text(min_size=1, max_size=20), finite, max_size=6)
)


def gaussians_in(draw, n: int, roi_min, roi_max) -> Gaussians:
    """Draw a Gaussian set with a seed from hypothesis (fast: tensors from a seeded generator)."""
    seed = draw(st.integers(0, 2**31 - 1))
    peaked = draw(st.sampled_from([0.5, 3.0, 30.0]))
    return random_gaussians(n, seed=seed, roi_min=roi_min, roi_max=roi_max, peaked=peaked)


@st.composite
def packets(draw, max_n: int = 40) -> GaussianPacket:
    r = draw(roi)
    n = draw(st.integers(0, max_n))
    return GaussianPacket(
        draw(ids), draw(ids), draw(counts), draw(counts), draw(counts), draw(poses), r[0], r[1],
        gaussians_in(draw, n, r[0], r[1]),
    )  # fmt: skip


def rotation_angle_deg(q1: torch.Tensor, q2: torch.Tensor) -> torch.Tensor:
    """Angle [P] in degrees of the rotation between unit quaternions q1, q2 [P, 4]."""
    dot = (q1.double() * q2.double()).sum(dim=1).abs().clamp(max=1.0)
    return torch.rad2deg(2 * torch.arccos(dot))


def header_map(data: bytes) -> dict:
    """The msgpack header of an encoded message (the envelope's layout: its length at byte 8)."""
    h_len = int.from_bytes(data[8:12], "little")
    return msgpack.unpackb(data[20 : 20 + h_len], raw=False)


def assert_same_header(a: GaussianPacket, b: GaussianPacket) -> None:
    assert a.header_fields() == b.header_fields()
    assert np.array_equal(a.sender_pose, b.sender_pose)
