import torch

from vogs_cp_core import covariances
from vogs_cp_core.oracle import CELL_SIZES, fit_gaussians_adaptive, fit_gaussians_to_points

RANGE = dict(range_min=(-20.0, -20.0, -2.3), range_max=(20.0, 20.0, 0.9))


def test_one_group_gets_the_points_mean_covariance_and_label():
    gen = torch.Generator().manual_seed(0)
    pts = torch.rand(500, 3, generator=gen, dtype=torch.float64) * torch.tensor([0.3, 0.3, 0.01]) + 0.05
    g = fit_gaussians_to_points(pts, torch.full((500,), 5), cell_size=0.4, min_scale=0.0, max_scale=10.0, **RANGE)
    assert len(g) == 1
    torch.testing.assert_close(g.means[0].double(), pts.mean(0), atol=1e-6, rtol=0)
    cov = torch.cov(pts.T, correction=0)
    torch.testing.assert_close(covariances(g)[0].double(), cov, atol=1e-6, rtol=1e-4)
    assert g.semantics[0].argmax() == 4 and g.semantics[0, 12] == 0  # label 5 is channel 4; no empty mass
    torch.testing.assert_close(g.semantics.sum(1), torch.ones(1))


def test_groups_split_by_cell_and_label_and_skip_unknown_and_outside():
    pts = torch.tensor([[0.1, 0.1, 0.1], [0.2, 0.1, 0.1], [0.1, 0.1, 0.1], [1.1, 0.1, 0.1], [30.0, 0, 0], [0.3, 0.3, 0]])
    labels = torch.tensor([1, 1, 2, 1, 1, 0])
    g = fit_gaussians_to_points(pts, labels, cell_size=0.4, **RANGE)
    assert len(g) == 3  # (cell 0, label 1), (cell 0, label 2), (cell 2, label 1); label 0 and x=30 dropped
    assert sorted(g.semantics.argmax(1).tolist()) == [0, 0, 1]
    assert (g.scales >= 0.2).all()  # the scale floor covers a voxel


def test_adaptive_follows_the_asked_count_and_never_exceeds_it():
    gen = torch.Generator().manual_seed(1)
    pts = (torch.rand(40_000, 3, generator=gen) * torch.tensor([40.0, 40.0, 0.05]) - torch.tensor([20.0, 20.0, 1.9]))
    labels = torch.full((40_000,), 5)
    small, cell_small = fit_gaussians_adaptive(pts, labels, max_gaussians=3_000, **RANGE)
    large, cell_large = fit_gaussians_adaptive(pts, labels, max_gaussians=30_000, **RANGE)
    assert len(small) <= 3_000 and len(large) <= 30_000
    assert len(large) > len(small) and cell_large < cell_small
    assert cell_small in CELL_SIZES and cell_large in CELL_SIZES
    torch.testing.assert_close(large.opacities, torch.full_like(large.opacities, (cell_large / 0.4) ** 2))


def test_start_cell_is_kept_while_it_fits():
    gen = torch.Generator().manual_seed(2)
    pts = torch.rand(20_000, 3, generator=gen) * torch.tensor([40.0, 40.0, 0.05]) - torch.tensor([20.0, 20.0, 1.9])
    labels = torch.full((20_000,), 5)
    g, cell = fit_gaussians_adaptive(pts, labels, max_gaussians=30_000, start_cell=0.4, **RANGE)
    assert cell == 0.4 and len(g) < 30_000
    g, cell = fit_gaussians_adaptive(pts, labels, max_gaussians=3_000, start_cell=0.1, **RANGE)
    assert cell != 0.1 and len(g) <= 3_000


def test_numba_and_torch_backends_agree():
    gen = torch.Generator().manual_seed(3)
    # Planar patches (ground, walls) plus scattered points: flat, thin and degenerate groups.
    ground = torch.rand(20_000, 3, generator=gen, dtype=torch.float64) * torch.tensor([30.0, 30.0, 0.02])
    wall = torch.rand(8_000, 3, generator=gen, dtype=torch.float64) * torch.tensor([0.05, 12.0, 2.5])
    pts = torch.cat((ground - torch.tensor([15.0, 15.0, 1.9]), wall + torch.tensor([4.0, -6.0, -1.8]),
                     torch.tensor([[1.0, 1.0, 0.0]] * 3, dtype=torch.float64)))
    labels = torch.cat((torch.full((20_000,), 7), torch.full((8_000,), 2), torch.tensor([0, 13, 4])))
    for cell in (0.4, 0.15):
        a = fit_gaussians_to_points(pts, labels, cell_size=cell, max_gaussians=5_000, backend="numba", **RANGE)
        b = fit_gaussians_to_points(pts, labels, cell_size=cell, max_gaussians=5_000, backend="torch", **RANGE)
        assert len(a) == len(b) > 100
        torch.testing.assert_close(a.means, b.means, atol=1e-5, rtol=0)
        torch.testing.assert_close(a.scales, b.scales, atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(covariances(a), covariances(b), atol=1e-4, rtol=1e-3)
        assert torch.equal(a.semantics, b.semantics) and torch.equal(a.opacities, b.opacities)
        # Unit quaternions with w >= 0: proper rotations, whatever the eigenvector signs.
        torch.testing.assert_close(a.rotations.norm(dim=1), torch.ones(len(a)), atol=1e-5, rtol=0)


def test_unknown_backend_is_refused():
    import pytest

    with pytest.raises(ValueError, match="backend"):
        fit_gaussians_to_points(torch.zeros(1, 3), torch.ones(1), backend="cuda", **RANGE)
