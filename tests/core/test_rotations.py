"""Quaternions, rotation matrices and the OPV2V pose convention, against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from vogs_cp_core import (
    pose_to_matrix,
    q2r,
    quat_canonical,
    quat_conjugate,
    quat_multiply,
    r2q,
    random_quaternions,
    relative_transform,
    rigid_inverse,
)

RZ90 = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _rx(deg: float) -> torch.Tensor:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return torch.tensor([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=torch.float64)


def _ry(deg: float) -> torch.Tensor:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=torch.float64)


def _rz(deg: float) -> torch.Tensor:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=torch.float64)


def _axis_angle_quat(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """axis [N, 3] unit, angle [N] radians -> [N, 4]."""
    return torch.cat((torch.cos(angle / 2)[:, None], axis * torch.sin(angle / 2)[:, None]), dim=-1)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_identity_matrix_gives_identity_quaternion_exactly(dtype):
    q = r2q(torch.eye(3, dtype=dtype))
    assert q.tolist() == [1.0, 0.0, 0.0, 0.0]


def test_q2r_of_hand_computed_quaternions():
    s = math.sqrt(0.5)
    assert torch.allclose(q2r(torch.tensor([s, 0.0, 0.0, s], dtype=torch.float64)), RZ90, atol=1e-15)
    # 180 degrees about x
    expected = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))
    assert torch.allclose(q2r(torch.tensor([0.0, 1.0, 0.0, 0.0], dtype=torch.float64)), expected, atol=1e-15)
    # q2r normalises: a scaled quaternion is the same rotation
    assert torch.allclose(q2r(torch.tensor([3.0, 0.0, 0.0, 3.0], dtype=torch.float64)), RZ90, atol=1e-15)


def test_r2q_of_hand_computed_matrices():
    s = math.sqrt(0.5)
    assert torch.allclose(r2q(RZ90), torch.tensor([s, 0, 0, s], dtype=torch.float64), atol=1e-15)
    for axis in range(3):
        flip = -torch.ones(3, dtype=torch.float64)
        flip[axis] = 1.0
        expected = torch.zeros(4, dtype=torch.float64)
        expected[axis + 1] = 1.0
        assert torch.allclose(r2q(torch.diag(flip)), expected, atol=1e-15)


def test_r2q_inverts_q2r_up_to_sign():
    gen = torch.Generator().manual_seed(0)
    q = torch.nn.functional.normalize(torch.randn(2000, 4, generator=gen, dtype=torch.float64), dim=-1)
    back = r2q(q2r(q))  # [N, 4]
    sign = torch.sign((back * q).sum(-1, keepdim=True))
    assert torch.allclose(back, sign * q, atol=1e-12)
    assert (back[:, 0] >= 0).all()


def test_near_180_degree_rotations_are_accurate():
    gen = torch.Generator().manual_seed(1)
    axis = torch.nn.functional.normalize(torch.randn(500, 3, generator=gen, dtype=torch.float64), dim=-1)
    angle = math.pi - torch.cat((torch.zeros(100), torch.logspace(-12, -2, 400))).double()
    q = _axis_angle_quat(axis, angle)
    r = q2r(q)
    back = r2q(r)
    assert torch.allclose(q2r(back), r, atol=1e-12)
    sign = torch.sign((back * q).sum(-1, keepdim=True))
    assert torch.allclose(back, sign * q, atol=1e-9)


def test_hamilton_product_hand_computed():
    i, j, k = (torch.eye(4, dtype=torch.float64)[n] for n in (1, 2, 3))
    assert torch.equal(quat_multiply(i, j), k)
    assert torch.equal(quat_multiply(j, i), -k)
    assert torch.equal(quat_multiply(i, i), -torch.eye(4, dtype=torch.float64)[0])


def test_hamilton_product_agrees_with_matrix_product():
    gen = torch.Generator().manual_seed(2)
    a = random_quaternions(300, generator=gen, dtype=torch.float64)
    b = random_quaternions(300, generator=gen, dtype=torch.float64)
    assert torch.allclose(q2r(quat_multiply(a, b)), q2r(a) @ q2r(b), atol=1e-12)
    # broadcasting one quaternion against many, as transform_gaussians does
    assert torch.allclose(q2r(quat_multiply(a[:1], b)), q2r(a[:1]) @ q2r(b), atol=1e-12)


def test_conjugate_is_inverse_and_canonical_keeps_rotation():
    gen = torch.Generator().manual_seed(3)
    q = random_quaternions(100, generator=gen, dtype=torch.float64)
    ident = torch.tensor([1.0, 0, 0, 0], dtype=torch.float64).expand_as(q)
    assert torch.allclose(quat_multiply(q, quat_conjugate(q)), ident, atol=1e-12)
    assert torch.allclose(q2r(quat_conjugate(q)), q2r(q).transpose(-1, -2), atol=1e-12)
    flipped = quat_canonical(-q)
    assert (flipped[:, 0] >= 0).all()
    assert torch.allclose(q2r(flipped), q2r(q), atol=1e-12)


def test_random_quaternions_are_unit_and_canonical():
    q = random_quaternions(1000, generator=torch.Generator().manual_seed(4))
    assert q.shape == (1000, 4) and q.dtype == torch.float32
    assert torch.allclose(q.norm(dim=-1), torch.ones(1000), atol=1e-6)
    assert (q[:, 0] >= 0).all()


def test_pose_to_matrix_yaw_only():
    t = pose_to_matrix([10.0, -5.0, 1.5, 0.0, 90.0, 0.0])
    expected = torch.eye(4, dtype=torch.float64)
    expected[:3, :3] = RZ90
    expected[:3, 3] = torch.tensor([10.0, -5.0, 1.5])
    assert torch.allclose(t, expected, atol=1e-15)
    # the agent's forward axis (x) points along world +y after a 90 degree yaw
    assert torch.allclose(
        t @ torch.tensor([1.0, 0, 0, 1], dtype=torch.float64),
        torch.tensor([10.0, -4.0, 1.5, 1], dtype=torch.float64),
    )


def test_pose_to_matrix_roll_and_pitch_hand_computed():
    # CARLA is left-handed: a positive roll or pitch turns the other way than the right-handed matrices.
    roll = pose_to_matrix([0, 0, 0, 90.0, 0, 0])[:3, :3]
    assert torch.allclose(
        roll, torch.tensor([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]], dtype=torch.float64), atol=1e-15
    )
    pitch = pose_to_matrix([0, 0, 0, 0, 0, 90.0])[:3, :3]
    assert torch.allclose(
        pitch, torch.tensor([[0.0, 0, -1], [0, 1, 0], [1, 0, 0]], dtype=torch.float64), atol=1e-15
    )


def _opencood_x_to_world(pose):
    """OpenCOOD's x_to_world, written out in numpy as that repository does."""
    x, y, z, roll, yaw, pitch = pose
    c_y, s_y = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
    c_r, s_r = np.cos(np.radians(roll)), np.sin(np.radians(roll))
    c_p, s_p = np.cos(np.radians(pitch)), np.sin(np.radians(pitch))
    m = np.identity(4)
    m[0, 3], m[1, 3], m[2, 3] = x, y, z
    m[0, 0] = c_p * c_y
    m[0, 1] = c_y * s_p * s_r - s_y * c_r
    m[0, 2] = -c_y * s_p * c_r - s_y * s_r
    m[1, 0] = s_y * c_p
    m[1, 1] = s_y * s_p * s_r + c_y * c_r
    m[1, 2] = -s_y * s_p * c_r + c_y * s_r
    m[2, 0] = s_p
    m[2, 1] = -c_p * s_r
    m[2, 2] = c_p * c_r
    return m


def test_pose_to_matrix_matches_opencood_and_euler_factorisation():
    rng = np.random.default_rng(5)
    for _ in range(50):
        pose = [*rng.uniform(-100, 100, 3), *rng.uniform(-180, 180, 3)]
        t = pose_to_matrix(pose)
        assert np.allclose(t.numpy(), _opencood_x_to_world(pose), atol=1e-12)
        _, _, _, roll, yaw, pitch = pose
        assert torch.allclose(t[:3, :3], _rz(yaw) @ _ry(-pitch) @ _rx(-roll), atol=1e-12)
        assert torch.allclose(t[:3, :3] @ t[:3, :3].T, torch.eye(3, dtype=torch.float64), atol=1e-12)
        assert torch.linalg.det(t[:3, :3]).item() == pytest.approx(1.0, abs=1e-12)
    assert torch.equal(pose_to_matrix(torch.tensor(pose)), pose_to_matrix(pose))


def test_pose_to_matrix_rejects_wrong_length():
    with pytest.raises(ValueError, match=r"6 values \[x, y, z, roll, yaw, pitch\], got 5"):
        pose_to_matrix([0, 0, 0, 0, 0])


def _random_poses(n: int, seed: int) -> list[torch.Tensor]:
    rng = np.random.default_rng(seed)
    return [pose_to_matrix([*rng.uniform(-50, 50, 3), *rng.uniform(-180, 180, 3)]) for _ in range(n)]


def test_relative_transform_maps_points_between_frames():
    t_w_i, t_w_j = _random_poses(2, seed=6)
    p_j = torch.tensor([[3.0, -2.0, 0.5, 1.0], [0.0, 0.0, 0.0, 1.0]], dtype=torch.float64).T  # [4, 2]
    p_world = t_w_j @ p_j
    p_i = relative_transform(t_w_j, t_w_i) @ p_j
    assert torch.allclose(t_w_i @ p_i, p_world, atol=1e-10)


def test_relative_transform_composes_and_inverts():
    t_w_i, t_w_j, t_w_k = _random_poses(3, seed=7)
    k_to_i = relative_transform(t_w_k, t_w_i)
    assert torch.allclose(
        relative_transform(t_w_j, t_w_i) @ relative_transform(t_w_k, t_w_j), k_to_i, atol=1e-10
    )
    assert torch.allclose(relative_transform(t_w_i, t_w_i), torch.eye(4, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(relative_transform(t_w_i, t_w_k), torch.linalg.inv(k_to_i), atol=1e-10)


def test_rigid_inverse_equals_matrix_inverse():
    for t in _random_poses(5, seed=8):
        assert torch.allclose(rigid_inverse(t), torch.linalg.inv(t), atol=1e-10)
        assert torch.allclose(rigid_inverse(t) @ t, torch.eye(4, dtype=torch.float64), atol=1e-12)
