"""Covariances, rigid transforms of Gaussians and ROI culling: hand cases, invariants, brute-force oracle."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from vogs_cp_core import (
    NUM_CLASSES,
    Gaussians,
    covariances,
    cull_to_roi,
    pose_to_matrix,
    q2r,
    random_quaternions,
    reaching_roi,
    rigid_inverse,
    transform_gaussians,
)


def _random_gaussians(n: int, *, seed: int, dtype=torch.float64) -> Gaussians:
    gen = torch.Generator().manual_seed(seed)
    return Gaussians(
        means=(torch.rand(n, 3, generator=gen, dtype=dtype) - 0.5) * 40,
        scales=torch.exp(
            torch.empty(n, 3, dtype=dtype).uniform_(math.log(0.01), math.log(1.8), generator=gen)
        ),
        rotations=random_quaternions(n, generator=gen, dtype=dtype),
        opacities=torch.rand(n, generator=gen, dtype=dtype),
        semantics=torch.randn(n, NUM_CLASSES, generator=gen, dtype=dtype),
    )


def _random_rigid(seed: int) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    return pose_to_matrix([*rng.uniform(-30, 30, 3), *rng.uniform(-180, 180, 3)])


def test_covariances_hand_computed():
    s = math.sqrt(0.5)
    g = Gaussians(
        means=torch.zeros(2, 3, dtype=torch.float64),
        scales=torch.tensor([[1.0, 2.0, 3.0], [1.0, 2.0, 3.0]], dtype=torch.float64),
        rotations=torch.tensor(
            [[1.0, 0, 0, 0], [s, 0, 0, s]], dtype=torch.float64
        ),  # identity, 90 deg about z
        opacities=torch.ones(2, dtype=torch.float64),
        semantics=torch.zeros(2, NUM_CLASSES, dtype=torch.float64),
    )
    cov = covariances(g)
    assert cov.shape == (2, 3, 3)
    assert torch.allclose(cov[0], torch.diag(torch.tensor([1.0, 4.0, 9.0], dtype=torch.float64)), atol=1e-14)
    # the 90 degree yaw swaps the x and y axis lengths
    assert torch.allclose(cov[1], torch.diag(torch.tensor([4.0, 1.0, 9.0], dtype=torch.float64)), atol=1e-14)


def test_covariances_are_symmetric_positive_definite_with_scale_eigenvalues():
    g = _random_gaussians(200, seed=0)
    cov = covariances(g)
    assert torch.allclose(cov, cov.transpose(-1, -2), atol=1e-14)
    eig = torch.linalg.eigvalsh(cov)  # [P, 3] ascending
    assert torch.allclose(eig, torch.sort(g.scales**2, dim=-1).values, rtol=1e-9, atol=1e-14)


@pytest.mark.parametrize("seed", range(5))
def test_transformed_covariance_equals_u_sigma_ut(seed):
    g = _random_gaussians(300, seed=seed)
    t = _random_rigid(100 + seed)
    u = t[:3, :3]
    moved = transform_gaussians(g, t)
    assert torch.allclose(covariances(moved), u @ covariances(g) @ u.T, atol=1e-11)
    assert torch.allclose(moved.means, g.means @ u.T + t[:3, 3], atol=1e-11)
    assert torch.allclose(q2r(moved.rotations), u @ q2r(g.rotations), atol=1e-12)
    assert (moved.rotations[:, 0] >= 0).all()
    for name in ("scales", "opacities", "semantics"):
        assert torch.equal(getattr(moved, name), getattr(g, name)), name


def test_transform_then_inverse_is_identity():
    g = _random_gaussians(300, seed=10)
    t = _random_rigid(11)
    back = transform_gaussians(transform_gaussians(g, t), rigid_inverse(t))
    assert torch.allclose(back.means, g.means, atol=1e-11)
    assert torch.allclose(covariances(back), covariances(g), atol=1e-11)
    sign = torch.sign((back.rotations * g.rotations).sum(-1, keepdim=True))
    assert torch.allclose(back.rotations, sign * g.rotations, atol=1e-12)


def test_transform_by_identity_changes_nothing_and_keeps_float32():
    g = _random_gaussians(50, seed=12, dtype=torch.float32)
    moved = transform_gaussians(g, torch.eye(4))
    assert moved.dtype == torch.float32
    assert torch.equal(moved.means, g.means)
    assert torch.equal(moved.rotations, g.rotations)


def test_transform_hand_computed_yaw_and_shift():
    g = Gaussians(
        means=torch.tensor([[1.0, 0.0, 0.5]], dtype=torch.float64),
        scales=torch.tensor([[2.0, 0.5, 1.0]], dtype=torch.float64),
        rotations=torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64),
        opacities=torch.ones(1, dtype=torch.float64),
        semantics=torch.zeros(1, NUM_CLASSES, dtype=torch.float64),
    )
    moved = transform_gaussians(g, pose_to_matrix([5.0, 0.0, 0.0, 0.0, 90.0, 0.0]))
    assert torch.allclose(moved.means, torch.tensor([[5.0, 1.0, 0.5]], dtype=torch.float64), atol=1e-14)
    s = math.sqrt(0.5)
    assert torch.allclose(moved.rotations, torch.tensor([[s, 0, 0, s]], dtype=torch.float64), atol=1e-14)
    # the long axis (x, 2 m) now lies along y
    assert torch.allclose(
        covariances(moved)[0], torch.diag(torch.tensor([0.25, 4.0, 1.0], dtype=torch.float64))
    )


def test_transform_is_differentiable_in_means_and_rotations():
    g = _random_gaussians(10, seed=13)
    means = g.means.clone().requires_grad_(True)
    rotations = g.rotations.clone().requires_grad_(True)
    moved = transform_gaussians(
        Gaussians(means, g.scales, rotations, g.opacities, g.semantics), _random_rigid(14)
    )
    (moved.means.sum() + moved.rotations.sum()).backward()
    assert means.grad is not None and rotations.grad is not None
    assert torch.isfinite(means.grad).all() and torch.isfinite(rotations.grad).all()


def test_transform_rejects_a_3x3_matrix():
    with pytest.raises(ValueError, match=r"transform must be \[4, 4\], got \[3, 3\]"):
        transform_gaussians(_random_gaussians(3, seed=15), torch.eye(3))


def _brute_force_cull_mask(g: Gaussians, lo, hi, min_opacity: float) -> list[bool]:
    keep = []
    for mean, opacity in zip(g.means.tolist(), g.opacities.tolist()):
        inside = all(lo[d] <= mean[d] <= hi[d] for d in range(3))
        keep.append(inside and opacity >= min_opacity)
    return keep


def test_cull_to_roi_equals_brute_force_and_is_idempotent():
    g = _random_gaussians(2000, seed=16)
    lo, hi = (-10.0, -15.0, -2.0), (12.0, 5.0, 3.0)
    kept, mask = cull_to_roi(g, lo, hi, min_opacity=0.3)
    assert mask.dtype == torch.bool and mask.shape == (2000,)
    assert mask.tolist() == _brute_force_cull_mask(g, lo, hi, 0.3)
    assert 0 < len(kept) < len(g)
    assert torch.equal(kept.means, g.means[mask])
    again, mask_again = cull_to_roi(kept, lo, hi, min_opacity=0.3)
    assert mask_again.all()
    assert torch.equal(again.means, kept.means) and torch.equal(again.semantics, kept.semantics)


def test_cull_to_roi_bounds_are_inclusive_and_default_opacity_is_001():
    g = Gaussians(
        means=torch.tensor(
            [[1.0, 1.0, 1.0], [1.0, 1.0, 1.0], [-1.0, 0.0, 0.0], [1.0 + 1e-9, 0, 0]], dtype=torch.float64
        ),
        scales=torch.ones(4, 3, dtype=torch.float64),
        rotations=torch.tensor([[1.0, 0, 0, 0]] * 4, dtype=torch.float64),
        opacities=torch.tensor([0.01, 0.0099, 1.0, 1.0], dtype=torch.float64),
        semantics=torch.zeros(4, NUM_CLASSES, dtype=torch.float64),
    )
    _, mask = cull_to_roi(g, torch.tensor([-1.0, -1.0, -1.0]), torch.tensor([1.0, 1.0, 1.0]))
    assert mask.tolist() == [True, False, True, False]


def test_cull_to_roi_rejects_a_two_value_box():
    with pytest.raises(ValueError, match="roi_min and roi_max must each hold 3 values"):
        cull_to_roi(_random_gaussians(3, seed=17), (0.0, 0.0), (1.0, 1.0))


@pytest.mark.parametrize("seed", range(6))
def test_every_gaussian_culled_into_the_roi_comes_from_an_anchor_that_reaches_it(seed):
    """Gaussians anywhere within reach of their anchors (the cube's corners included), moved and culled
    as a sender packages them: each one kept comes from an anchor reaching_roi keeps, and the anchors
    kept are not all of them."""
    gen = torch.Generator().manual_seed(seed)
    anchors = ((torch.rand(4000, 3, generator=gen) - 0.5) * torch.tensor([40.0, 40.0, 3.2])).float()
    reach = 2.0
    steps = torch.where(torch.rand(4000, 3, generator=gen) < 0.5, -reach, reach)  # corners: the farthest
    steps = torch.where(torch.rand(4000, 1, generator=gen) < 0.5, steps, steps * torch.rand(4000, 3, generator=gen))
    g = _random_gaussians(4000, seed=seed, dtype=torch.float32)
    g = Gaussians(anchors + steps, g.scales, g.rotations, torch.ones(4000), g.semantics)
    rng = np.random.default_rng(seed)
    transform = pose_to_matrix([*rng.uniform(-25, 25, 2), rng.uniform(-0.5, 0.5), 0.0, 0.0, rng.uniform(-180, 180)])
    roi_min, roi_max = (-20.0, -20.0, -2.3), (20.0, 20.0, 0.9)
    kept = reaching_roi(anchors, reach, transform, roi_min, roi_max)
    _, culled = cull_to_roi(transform_gaussians(g, transform), roi_min, roi_max)
    assert bool(culled.any()) and not bool(kept.all())
    assert not bool((culled & ~kept).any())
    # with no reach an anchor is kept exactly when its own point is in the box (up to the margin)
    _, anchors_in = cull_to_roi(transform_gaussians(Gaussians(anchors, g.scales, g.rotations, g.opacities, g.semantics),
                                                    transform), roi_min, roi_max)
    assert not bool((anchors_in & ~reaching_roi(anchors, 0.0, transform, roi_min, roi_max)).any())


def test_reaching_roi_rejects_bad_shapes():
    with pytest.raises(ValueError, match=r"anchors must be \[P, 3\]"):
        reaching_roi(torch.zeros(4, 2), 1.0, torch.eye(4), (0, 0, 0), (1, 1, 1))
    with pytest.raises(ValueError, match="transform must be"):
        reaching_roi(torch.zeros(4, 3), 1.0, torch.eye(3), (0, 0, 0), (1, 1, 1))
    with pytest.raises(ValueError, match=">= 0"):
        reaching_roi(torch.zeros(4, 3), -1.0, torch.eye(4), (0, 0, 0), (1, 1, 1))
