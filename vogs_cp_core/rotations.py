"""Quaternions (w, x, y, z), rotation matrices and the OPV2V pose convention."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor


def quat_normalize(q: Tensor) -> Tensor:
    """q: [..., 4] -> unit quaternions [..., 4]."""
    return q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def quat_canonical(q: Tensor) -> Tensor:
    """Fix the sign so that w >= 0 (q and -q are one rotation). q: [..., 4]."""
    return torch.where(q[..., :1] < 0, -q, q)


def quat_conjugate(q: Tensor) -> Tensor:
    """q: [..., 4] -> q* [..., 4] (the inverse of a unit quaternion)."""
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def quat_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product a (x) b; a, b: [..., 4] broadcastable -> [..., 4]."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        (
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ),
        dim=-1,
    )


def q2r(q: Tensor) -> Tensor:
    """Unit quaternions [..., 4] (w, x, y, z) -> rotation matrices [..., 3, 3]."""
    q = quat_normalize(q)
    w, x, y, z = q.unbind(-1)
    rows = (
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    )  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def r2q(m: Tensor) -> Tensor:
    """Rotation matrices [..., 3, 3] -> unit quaternions [..., 4] with w >= 0.

    Shepperd's method: of the four candidate formulas, each matrix uses the one whose divisor
    (trace or a diagonal element) is largest, so the identity gives (1, 0, 0, 0) exactly and
    near-180-degree rotations stay accurate.
    """
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    d = torch.stack((m00 + m11 + m22, m00 - m11 - m22, -m00 + m11 - m22, -m00 - m11 + m22), dim=-1)
    branch = d.argmax(dim=-1)  # [...]
    s = torch.sqrt((1.0 + d.gather(-1, branch.unsqueeze(-1)).squeeze(-1)).clamp_min(1e-12)) * 2  # 4 |q_b|
    a21, a12 = m[..., 2, 1], m[..., 1, 2]
    a02, a20 = m[..., 0, 2], m[..., 2, 0]
    a10, a01 = m[..., 1, 0], m[..., 0, 1]
    candidates = torch.stack(
        (
            torch.stack((s / 4, (a21 - a12) / s, (a02 - a20) / s, (a10 - a01) / s), -1),
            torch.stack(((a21 - a12) / s, s / 4, (a01 + a10) / s, (a02 + a20) / s), -1),
            torch.stack(((a02 - a20) / s, (a01 + a10) / s, s / 4, (a12 + a21) / s), -1),
            torch.stack(((a10 - a01) / s, (a02 + a20) / s, (a12 + a21) / s, s / 4), -1),
        ),
        dim=-2,
    )  # [..., 4 branches, 4]
    idx = branch[..., None, None].expand(*branch.shape, 1, 4)
    q = candidates.gather(-2, idx).squeeze(-2)
    return quat_canonical(quat_normalize(q))


def random_quaternions(n: int, *, generator: torch.Generator | None = None, dtype=torch.float32) -> Tensor:
    """n uniformly distributed unit quaternions [n, 4] with w >= 0."""
    q = torch.randn(n, 4, generator=generator, dtype=dtype)
    return quat_canonical(quat_normalize(q))


def pose_to_matrix(pose: Sequence[float] | Tensor, *, dtype: torch.dtype = torch.float64) -> Tensor:
    """OPV2V pose [x, y, z, roll, yaw, pitch] (metres, degrees, CARLA world) -> [4, 4] pose matrix.

    OpenCOOD's ``x_to_world``: the matrix maps the agent's frame to the world.
    """
    vals = pose.tolist() if isinstance(pose, Tensor) else [float(v) for v in pose]
    if len(vals) != 6:
        raise ValueError(f"an OPV2V pose has 6 values [x, y, z, roll, yaw, pitch], got {len(vals)}")
    x, y, z, roll, yaw, pitch = vals
    cy, sy = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
    cr, sr = math.cos(math.radians(roll)), math.sin(math.radians(roll))
    cp, sp = math.cos(math.radians(pitch)), math.sin(math.radians(pitch))
    return torch.tensor(
        [
            [cp * cy, cy * sp * sr - sy * cr, -cy * sp * cr - sy * sr, x],
            [sy * cp, sy * sp * sr + cy * cr, -sy * sp * cr + cy * sr, y],
            [sp, -cp * sr, cp * cr, z],
            [0.0, 0.0, 0.0, 1.0],
        ],
        dtype=dtype,
    )


def relative_transform(pose_from: Tensor, pose_to: Tensor) -> Tensor:
    """T_j->i = inv(T_w_i) T_w_j: maps points of frame j (pose_from, [4,4]) into frame i (pose_to)."""
    return torch.linalg.inv(pose_to) @ pose_from


def rigid_inverse(t: Tensor) -> Tensor:
    """Inverse of a rigid transform [4, 4]."""
    out = torch.eye(4, dtype=t.dtype, device=t.device)
    rot_t = t[:3, :3].transpose(0, 1)
    out[:3, :3] = rot_t
    out[:3, 3] = -rot_t @ t[:3, 3]
    return out
