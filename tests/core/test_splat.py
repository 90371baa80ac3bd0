"""Splatting: the torch and numba backends against the brute-force reference, and hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from vogs_cp_core import Gaussians, VoxelGrid, random_quaternions, transform_gaussians
from vogs_cp_core.splatting import EmptyGaussian, count_pairs, logits_to_labels, splat

# 10 x 10 x 6 voxels of 0.4 m, symmetric about the origin in x and y (a 90 degree yaw maps it onto itself)
GRID = VoxelGrid((-2.0, -2.0, -1.2), (2.0, 2.0, 1.2), (10, 10, 6))
MODES = ("additive", "probabilistic")
SUPPORTS = ("ellipsoid", "cube")


def random_gaussians(n: int, *, seed: int, dtype=torch.float64, margin: float = 0.2) -> Gaussians:
    """Means in and a little around GRID, kept 0.04 m or more from voxel faces (so the mean voxel of a
    moved copy is unambiguous), scales log-uniform in [0.08, 0.6], semantics in [0, 1]."""
    gen = torch.Generator().manual_seed(seed)
    lo = torch.tensor(GRID.range_min, dtype=torch.float64) - margin
    hi = torch.tensor(GRID.range_max, dtype=torch.float64) + margin
    means = lo + torch.rand(n, 3, generator=gen, dtype=torch.float64) * (hi - lo)
    frac = torch.remainder(means / 0.4, 1.0)
    means = means + (0.1 - frac).clamp_min(0) * 0.4 - (frac - 0.9).clamp_min(0) * 0.4
    log_s = torch.rand(n, 3, generator=gen, dtype=torch.float64) * math.log(0.6 / 0.08) + math.log(0.08)
    return Gaussians(
        means,
        torch.exp(log_s),
        random_quaternions(n, generator=gen, dtype=torch.float64),
        0.1 + 0.9 * torch.rand(n, generator=gen, dtype=torch.float64),
        torch.rand(n, 13, generator=gen, dtype=torch.float64),
    ).to(dtype=dtype)


def isotropic(mean, scale: float, opacity: float, semantics) -> Gaussians:
    t = lambda v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
    return Gaussians(t([mean]), t([[scale] * 3]), t([[1.0, 0, 0, 0]]), t([opacity]), t([semantics]))


@pytest.mark.parametrize("support", SUPPORTS)
@pytest.mark.parametrize("mode", MODES)
def test_torch_and_numba_equal_reference(mode, support):
    g = random_gaussians(40, seed=1)
    ref = splat(g, GRID, mode=mode, backend="reference", support=support)
    assert ref.shape == (10, 10, 6, 13) and ref.abs().max() > 0.5
    torch.testing.assert_close(splat(g, GRID, mode=mode, backend="torch", support=support), ref)
    numba = splat(g.to(dtype=torch.float32), GRID, mode=mode, backend="numba", support=support)
    assert numba.dtype == torch.float32
    torch.testing.assert_close(numba.double(), ref, atol=2e-5, rtol=1e-4)


def test_empty_gaussian_backends_agree_and_auto_is_numba_without_grad():
    g = random_gaussians(30, seed=2, dtype=torch.float32)
    empty = EmptyGaussian(weight=3.0)
    ref = splat(g.to(dtype=torch.float64), GRID, empty=empty, backend="reference")
    torch.testing.assert_close(
        splat(g, GRID, empty=empty, backend="numba").double(), ref, atol=2e-5, rtol=1e-4
    )
    torch.testing.assert_close(splat(g, GRID, empty=empty).double(), ref, atol=2e-5, rtol=1e-4)


def test_numba_is_independent_of_thread_count():
    g = random_gaussians(60, seed=3, dtype=torch.float32)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = splat(g, GRID, backend="numba")
        torch.set_num_threads(2)
        two = splat(g, GRID, backend="numba")
    finally:
        torch.set_num_threads(before)
    assert torch.equal(one, two)


@pytest.mark.parametrize("mode", MODES)
def test_torch_gradients_equal_reference_and_pass_gradcheck(mode):
    g = random_gaussians(3, seed=4)
    grid = VoxelGrid((-0.8, -0.8, -0.4), (0.8, 0.8, 0.4), (4, 4, 2))
    g = Gaussians(g.means * 0.3, g.scales, g.rotations, g.opacities * 0.9, g.semantics)
    leaves = [t.clone().requires_grad_(True) for t in g.as_tuple()]
    weight = torch.tensor(10.0, dtype=torch.float64, requires_grad=True)
    empty = EmptyGaussian(weight=weight) if mode == "additive" else None
    probe = torch.randn(4, 4, 2, 13, generator=torch.Generator().manual_seed(5), dtype=torch.float64)

    def grads(backend):
        out = splat(Gaussians(*leaves), grid, empty=empty, mode=mode, backend=backend, radius_sigmas=2.5)
        inputs = leaves + ([weight] if empty is not None else [])
        return torch.autograd.grad((out * probe).sum(), inputs)

    for got, want in zip(grads("torch"), grads("reference"), strict=True):
        assert want.abs().max() > 0
        torch.testing.assert_close(got, want)

    def f(means, scales, rotations, opacities, semantics, w):
        e = EmptyGaussian(weight=w) if mode == "additive" else None
        g = Gaussians(means, scales, rotations, opacities, semantics)
        return splat(g, grid, empty=e, mode=mode, backend="torch", radius_sigmas=2.5)

    # fast mode: the Jacobian against finite differences along random directions (the whole Jacobian took 416
    # backward passes, 5-9 s on 2 cores); the gradients themselves are held to the reference's above
    assert torch.autograd.gradcheck(f, (*leaves, weight), eps=1e-6, atol=1e-5, fast_mode=True)


@pytest.mark.parametrize("backend", ("reference", "torch", "numba"))
def test_single_isotropic_gaussian_on_a_voxel_centre(backend):
    a, s = 0.7, 0.3
    c = [0.1 * (k + 1) for k in range(13)]
    g = isotropic([0.2, -0.2, 0.2], s, a, c)  # centre of voxel (5, 4, 3)
    if backend == "numba":
        g = g.to(dtype=torch.float32)
    out = splat(g, GRID, backend=backend).double()
    expected = torch.tensor(c, dtype=torch.float64) * a
    tol = dict(atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(out[5, 4, 3], expected, **tol)
    face = expected * math.exp(-(0.4**2) / (2 * s**2))
    for idx in [(4, 4, 3), (6, 4, 3), (5, 3, 3), (5, 5, 3), (5, 4, 2), (5, 4, 4)]:
        torch.testing.assert_close(out[idx], face, **tol)
    # the cube has radius ceil(3 * 0.3 / 0.4) = 3 voxels: nothing beyond it
    assert out[5, 4, 3].sum() > 0 and out[1, 4, 3].abs().sum() == 0 and out[9, 4, 3].abs().sum() == 0


def test_ellipsoid_support_truncates_the_cube_corners():
    # s = 0.3: the voxel two steps away along x and y (0.8 m, 0.8 m) is in the cube but at
    # sqrt(2) * 0.8 / 0.3 = 3.77 sigma, outside the 3 sigma ellipsoid
    g = isotropic([0.2, -0.2, 0.2], 0.3, 1.0, [1.0] * 13)
    q = 2 * 0.8**2 / 0.3**2
    for backend in ("reference", "torch"):
        assert splat(g, GRID, backend=backend)[7, 6, 3, 0] == 0
        cube = splat(g, GRID, backend=backend, support="cube")[7, 6, 3, 0]
        assert cube.item() == pytest.approx(math.exp(-q / 2), rel=1e-9)


def test_numba_bounds_z_by_the_ellipsoid_not_the_cube():
    """The numba kernel loops z over the ellipsoid's own extent (sqrt(9 Sigma_zz)), not the cube of its
    largest scale: flat Gaussians, level and tilted, whose cube spans the grid's height while their
    ellipsoid spans a voxel or two, still give the reference's sums, and the pair finder its pairs."""
    from vogs_cp_core._splat_numba import support_pairs
    from vogs_cp_core.splatting import count_pairs

    g = random_gaussians(60, seed=5)
    level = torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=torch.float64).expand(30, 4)
    rotations = torch.cat((level, g.rotations[30:]))  # half level, half in random orientations
    scales = torch.tensor([[0.6, 0.5, 0.05]], dtype=torch.float64).expand(60, 3)
    flat = Gaussians(g.means, scales, rotations, g.opacities, g.semantics)
    ref = splat(flat, GRID, backend="reference")
    assert ref.abs().max() > 0.5
    torch.testing.assert_close(splat(flat.to(dtype=torch.float32), GRID, backend="numba").double(), ref,
                               atol=2e-5, rtol=1e-4)
    gi, _ = support_pairs(flat.to(dtype=torch.float32), GRID, radius_sigmas=3.0, support="ellipsoid")
    assert len(gi) == count_pairs(flat, GRID, 3.0, support="ellipsoid")


def test_numba_scanned_and_solved_columns_give_the_same_sums():
    """The numba kernel scans a column of at most ``z_scan`` voxels voxel by voxel and solves for a
    taller one's z range: the same pairs in the same order, so the same sums to the bit, and the
    reference's."""
    from vogs_cp_core._splat_numba import accumulate_lanes

    tall = VoxelGrid((-2.0, -2.0, -4.8), (2.0, 2.0, 4.8), (10, 10, 24))
    g = random_gaussians(60, seed=11, dtype=torch.float32)
    g = Gaussians(g.means, g.scales * 2.5, g.rotations, g.opacities, g.semantics)  # 3 sigma reach up to 4.5 m
    for grid in (GRID, tall):
        for mode in MODES:
            kw = dict(radius_sigmas=3.0, mode=mode, support="ellipsoid")
            scanned, solved = accumulate_lanes(g, grid, **kw, z_scan=1000), accumulate_lanes(g, grid, **kw, z_scan=0)
            assert np.abs(scanned).max() > 0.5 and np.array_equal(scanned, solved)
    tall_slab = splat(g, tall, backend="numba")[:, :, 9:15]  # GRID's z range inside the tall grid
    torch.testing.assert_close(tall_slab.double(), splat(g.to(dtype=torch.float64), GRID, backend="reference"),
                               atol=2e-5, rtol=1e-4)


@pytest.mark.parametrize("backend", ("torch", "numba"))
def test_shifting_gaussians_by_one_voxel_shifts_the_grid(backend):
    dtype = torch.float32 if backend == "numba" else torch.float64
    g = random_gaussians(40, seed=6)
    shifted = Gaussians(g.means + torch.tensor([0.4, 0.0, 0.0]).double(), *g.as_tuple()[1:])
    out = splat(g.to(dtype=dtype), GRID, backend=backend)
    out_shifted = splat(shifted.to(dtype=dtype), GRID, backend=backend)
    torch.testing.assert_close(out_shifted[1:], out[:-1], atol=2e-5, rtol=1e-4)
    z_shift = Gaussians(g.means + torch.tensor([0.0, 0.0, -0.4]).double(), *g.as_tuple()[1:])
    out_z = splat(z_shift.to(dtype=dtype), GRID, backend=backend)
    torch.testing.assert_close(out_z[:, :, :-1], out[:, :, 1:], atol=2e-5, rtol=1e-4)


@pytest.mark.parametrize("mode", MODES)
def test_yaw_of_90_degrees_rotates_the_grid(mode):
    g = random_gaussians(40, seed=7)
    yaw = torch.tensor([[0.0, -1, 0, 0], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=torch.float64)
    out = splat(g, GRID, mode=mode, backend="torch")
    out_rot = splat(transform_gaussians(g, yaw), GRID, mode=mode, backend="torch")
    # (x, y) -> (-y, x): voxel (i, j) goes to (9 - j, i)
    i, j = torch.meshgrid(torch.arange(10), torch.arange(10), indexing="ij")
    torch.testing.assert_close(out_rot[9 - j, i], out[i, j])
    assert out.abs().max() > 0.5


def test_empty_gaussian_hand_computed_and_normal_gaussians_leave_the_empty_channel():
    grid = VoxelGrid((0.0, 0.0, -0.8), (0.8, 0.4, 0.0), (2, 1, 2))  # centres x 0.2, 0.6; y 0.2; z -0.6, -0.2
    g = isotropic([0.2, 0.2, -0.6], 0.3, 0.5, [0.0] * 12 + [100.0])  # its own empty channel is ignored
    empty = EmptyGaussian()
    for backend in ("reference", "torch"):
        out = splat(g, grid, empty=empty, backend=backend)
        for ix, x in enumerate((0.2, 0.6)):
            for iz, z in enumerate((-0.6, -0.2)):
                dens = math.exp(-0.5 * ((x / 50) ** 2 + (0.2 / 50) ** 2 + ((z + 0.7) / 4) ** 2))
                assert out[ix, 0, iz, 12].item() == pytest.approx(10 * dens, rel=1e-12)
        assert out[..., :12].abs().sum() == 0
    weight = torch.tensor(10.0, dtype=torch.float64, requires_grad=True)
    out = splat(g, grid, empty=EmptyGaussian(weight=weight), backend="torch")
    (grad,) = torch.autograd.grad(out[..., 12].sum(), weight)
    assert grad.item() == pytest.approx(out[..., 12].sum().item() / 10, rel=1e-12)
    assert EmptyGaussian.learnable().weight.requires_grad


def test_probabilistic_mode_hand_computed():
    grid = VoxelGrid((0.0, 0.0, 0.0), (0.8, 0.4, 0.4), (2, 1, 1))  # centres (0.2, 0.2, 0.2), (0.6, 0.2, 0.2)
    t = lambda v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
    c1 = [1.0] + [0.0] * 12
    c2 = [0.0, 1.0] + [0.0] * 11
    g = Gaussians(
        t([[0.2, 0.2, 0.2], [0.6, 0.2, 0.2]]),
        t([[0.4] * 3, [0.2] * 3]),
        t([[1.0, 0, 0, 0]] * 2),
        t([0.8, 0.5]),
        t([c1, c2]),
    )
    for backend in ("reference", "torch"):
        out = splat(g, grid, mode="probabilistic", backend=backend)
        g1_far = math.exp(-0.5 * (0.4 / 0.4) ** 2)  # Gaussian 1 at voxel 1 (1 sigma)
        g2_far = math.exp(-0.5 * (0.4 / 0.2) ** 2)  # Gaussian 2 at voxel 0 (2 sigma)
        for v, (d1, d2) in enumerate([(1.0, g2_far), (g1_far, 1.0)]):
            occupancy = 1 - (1 - 0.8 * d1) * (1 - 0.5 * d2)
            r1, r2 = 0.8 * d1 / 0.4**3, 0.5 * d2 / 0.2**3
            assert out[v, 0, 0, 0].item() == pytest.approx(occupancy * r1 / (r1 + r2), rel=1e-12)
            assert out[v, 0, 0, 1].item() == pytest.approx(occupancy * r2 / (r1 + r2), rel=1e-12)
            assert out[v, 0, 0, 12].item() == pytest.approx(1 - occupancy, rel=1e-12)
            assert out[v, 0, 0, 2:12].abs().sum() == 0


def test_probabilistic_mode_far_from_every_gaussian_is_empty():
    g = isotropic([-1.8, -1.8, -1.0], 0.1, 1.0, [1.0] * 13)
    out = splat(g, GRID, mode="probabilistic", backend="torch")
    expected = torch.zeros(13, dtype=torch.float64)
    expected[12] = 1.0
    assert torch.equal(out[9, 9, 5], expected)
    assert out[0, 0, 0, 12] < 1e-5  # an opacity-1 Gaussian at its centre: occupied


def test_logits_to_labels():
    logits = torch.zeros(2, 1, 1, 13)
    logits[0, 0, 0, 4] = 1.0
    logits[1, 0, 0, 12] = 2.0
    labels = logits_to_labels(logits)
    assert labels.dtype == torch.uint8 and labels.flatten().tolist() == [5, 13]
    with pytest.raises(ValueError, match=r"logits must be \[X, Y, Z, 13\], got \[2, 13\]"):
        logits_to_labels(torch.zeros(2, 13))


def test_count_pairs_hand_computed():
    # s = 0.2: radius ceil(3 * 0.2 / 0.4) = 2 voxels, a 5 x 5 x 5 cube
    centre = isotropic([0.2, 0.2, 0.2], 0.2, 1.0, [1.0] * 13)
    assert count_pairs(centre, GRID) == 125
    corner = isotropic([-1.8, -1.8, -1.0], 0.2, 1.0, [1.0] * 13)  # voxel (0, 0, 0): 3 x 3 x 3 left
    assert count_pairs(corner, GRID) == 27
    outside = isotropic([5.0, 0.0, 0.0], 0.2, 1.0, [1.0] * 13)
    assert count_pairs(Gaussians.cat([centre, corner, outside]), GRID) == 152
    # inside 3 sigma = 0.6 m of a voxel centre: offsets (i, j, k) with 0.16 (i^2 + j^2 + k^2) <= 0.36,
    # that is i^2 + j^2 + k^2 <= 2: 1 + 6 + 12 = 19 voxels
    assert count_pairs(centre, GRID, support="ellipsoid") == 19


def test_bad_arguments_are_named():
    g = isotropic([0.0, 0.0, 0.0], 0.2, 1.0, [1.0] * 13)
    with pytest.raises(ValueError, match="splat mode must be one of"):
        splat(g, GRID, mode="max")
    with pytest.raises(ValueError, match="splat backend must be one of"):
        splat(g, GRID, backend="cuda")
    with pytest.raises(ValueError, match="probabilistic mode models empty space"):
        splat(g, GRID, mode="probabilistic", empty=EmptyGaussian())
    grad = Gaussians(g.means.requires_grad_(True), *g.as_tuple()[1:])
    with pytest.raises(ValueError, match="'numba' is forward only"):
        splat(grad, GRID, backend="numba")
    assert splat(grad, GRID).requires_grad  # auto falls back to torch when grad is needed


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("mode", MODES)
def test_torch_backend_on_cuda_equals_the_cpu_reference(mode):
    g = random_gaussians(40, seed=8)
    empty = EmptyGaussian() if mode == "additive" else None
    ref = splat(g, GRID, mode=mode, empty=empty, backend="reference")
    leaves = [t.cuda().requires_grad_(True) for t in g.as_tuple()]
    out = splat(Gaussians(*leaves), GRID, mode=mode, empty=empty)  # auto: torch, the only backend on CUDA
    assert out.device.type == "cuda"
    torch.testing.assert_close(out.cpu(), ref)
    out.sum().backward()
    assert all(t.grad is not None and torch.isfinite(t.grad).all() for t in leaves)


@pytest.mark.parametrize("with_empty", [True, False])
def test_splat_labels_equal_the_argmax_of_the_splats(with_empty):
    from vogs_cp_core import splat_labels

    own = random_gaussians(60, seed=21, dtype=torch.float32)
    other = random_gaussians(40, seed=22, dtype=torch.float32)
    empty = EmptyGaussian(weight=0.3) if with_empty else None
    single, stacked = splat_labels(own, GRID, empty=empty, stacked_with=other)
    assert single.dtype == torch.uint8 and single.shape == GRID.shape
    expected_single = logits_to_labels(splat(own, GRID, empty=empty, backend="numba"))
    logits_both = splat(own, GRID, empty=empty, backend="numba") + splat(other, GRID, backend="numba")
    if with_empty:
        logits_both[..., 12] = splat(own, GRID, empty=empty, backend="numba")[..., 12]
    assert torch.equal(single, expected_single)
    assert torch.equal(stacked, logits_to_labels(logits_both))
    # The torch path (float64 here) gives the same labels as the compiled one.
    single64, stacked64 = splat_labels(own.to(dtype=torch.float64), GRID, empty=empty,
                                       stacked_with=other.to(dtype=torch.float64))
    assert (single64 == single).float().mean() > 0.999 and (stacked64 == stacked).float().mean() > 0.999
    alone, none = splat_labels(own, GRID, empty=empty)
    assert none is None and torch.equal(alone, single)


@pytest.mark.parametrize("with_empty", [True, False])
def test_labels_of_sums_less_equals_passing_the_difference(with_empty):
    """labels_of_sums(sums, extra=a, less=r) is labels_of_sums(sums, extra=a - r) to the voxel: the
    compiled pass rounds a - r first, as the tensor would be (the ego's learned fusion: its added
    Gaussians' sums less those of the own ones it replaced)."""
    from vogs_cp_core import labels_of_sums

    own, added, replaced = (splat(random_gaussians(n, seed=s, dtype=torch.float32), GRID, backend="numba")
                            for n, s in ((60, 31), (40, 32), (20, 33)))
    empty = EmptyGaussian(weight=0.3) if with_empty else None
    single, fused = labels_of_sums(own, GRID, empty=empty, extra=added, less=replaced)
    expected_single, expected_fused = labels_of_sums(own, GRID, empty=empty, extra=added - replaced)
    assert torch.equal(single, expected_single) and torch.equal(fused, expected_fused)
    # the torch path (float64) takes the same arguments
    single64, fused64 = labels_of_sums(own.double(), GRID, empty=empty, extra=added.double(), less=replaced.double())
    assert (single64 == single).float().mean() > 0.999 and (fused64 == fused).float().mean() > 0.999
    with pytest.raises(ValueError, match="less needs extra"):
        labels_of_sums(own, GRID, less=replaced)

@pytest.mark.parametrize("threads", [1, 2])
def test_numba_splat_from_two_python_threads_at_once(threads):
    """An agent splats on its encoder thread and its main thread at the same time."""
    from concurrent.futures import ThreadPoolExecutor

    g = random_gaussians(300, seed=31, dtype=torch.float32)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        expected = splat(g, GRID, backend="numba")
        with ThreadPoolExecutor(max_workers=2) as pool:
            results = list(pool.map(lambda _: splat(g, GRID, backend="numba"), range(8)))
    finally:
        torch.set_num_threads(before)
    assert all(torch.equal(r, expected) for r in results)


def test_numba_pair_finder_equals_the_dense_torch_pairs_and_pair_sums_equal_splat():
    from vogs_cp_core import splatting

    g = random_gaussians(60, seed=7, dtype=torch.float32, margin=0.6)
    compiled, dense = set(), set()
    for finder, found in (("compiled", compiled), ("dense", dense)):
        for gi, vox in splatting._support_pairs(g, GRID, 3.0, 9.0, finder):
            found |= set(zip(gi.tolist(), vox.tolist()))
    # the same pairs but for a voxel centre within float rounding of the 3-sigma surface
    assert len(compiled ^ dense) <= 2 and len(compiled) > 500
    pairs = splatting.support_pairs(g, GRID)
    assert pairs.gi.numel() == len(compiled)
    coef = splatting.pair_coefficients(g, "additive")
    torch.testing.assert_close(pairs.sums(coef, GRID), splat(g, GRID, backend="numba"), atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match=r"coefficients must be \[60, 13\]"):
        pairs.sums(coef[:5], GRID)


def test_compiled_kernels_leave_torch_one_thread():
    """An agent runs with OMP_NUM_THREADS=1; warming the compiled kernels (which starts numba's
    threading layer) must keep torch at one thread and numba off OpenMP. With the OpenMP layer,
    started by the first kernel before a later choice of layer could apply, torch went to 2 threads
    in every agent and a stacking fusion took 23 ms instead of 0.6 ms."""
    import os
    import subprocess
    import sys

    code = (
        "import torch, numba\n"
        "from vogs_cp_core import _splat_numba, _encoder_numba\n"
        "_splat_numba.warm_up(); _encoder_numba.warm_up(threads=1)\n"
        "print(torch.get_num_threads(), numba.threading_layer())\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_THREADING_LAYER"}
    env["OMP_NUM_THREADS"] = "1"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["1", "workqueue"]


def test_slp_compilation_can_be_turned_off(monkeypatch):
    import numba

    from vogs_cp_core import _splat_numba

    seen = []
    record = lambda *args: seen.append(numba.config.SLP_VECTORIZE) or args  # noqa: E731
    assert _splat_numba.slp_enabled()
    assert _splat_numba._SlpKernel(record)(1, 2) == (1, 2)
    assert seen == [1] and numba.config.SLP_VECTORIZE == 0  # on for the first call only, then back
    monkeypatch.setenv("VOGS_CP_NUMBA_SLP", "0")
    assert not _splat_numba.slp_enabled()
    _splat_numba._SlpKernel(record)()
    assert seen == [1, 0]


def test_label_flips_count_the_known_voxels_each_gaussian_decides_alone():
    """label_flips against leaving each Gaussian out and splatting the rest again, on a grid with
    unknown voxels (gt 0), which never count."""
    from vogs_cp_core.splatting import label_flips, splat_labels

    g = random_gaussians(24, seed=11, dtype=torch.float32)
    empty = EmptyGaussian(weight=0.3)
    gt = torch.randint(0, 14, GRID.shape, generator=torch.Generator().manual_seed(3), dtype=torch.uint8)
    labels, _ = splat_labels(g, GRID, empty=empty)
    expected = []
    for i in range(len(g)):
        keep = torch.arange(len(g)) != i
        without, _ = splat_labels(g[keep], GRID, empty=empty)
        expected.append(int(((without != labels) & (gt > 0)).sum()))
    flips = label_flips(g, GRID, empty=empty, gt=gt)
    assert flips.dtype == torch.float64 and flips.shape == (len(g),)
    assert flips.tolist() == expected
    assert sum(expected) > 0 and min(expected) == 0  # some decide labels, some none
    with pytest.raises(ValueError, match="gt must be"):
        label_flips(g, GRID, empty=empty, gt=gt[:, :, :2])
