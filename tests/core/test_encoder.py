"""The image-to-Gaussian encoder: shapes, value ranges, keypoints, masking of invalid projections, overfit."""

from __future__ import annotations

import math

import pytest
import torch

from vogs_cp_core import VoxelGrid
from vogs_cp_core.encoder import EncoderConfig, GaussianEncoder
from vogs_cp_core.losses import occupancy_loss
from vogs_cp_core.splatting import EmptyGaussian, splat

# UE4 camera axes (x forward, y right, z up) -> OpenCV (x right, y down, z forward).
UE4_TO_OPENCV = torch.tensor([[0.0, 1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]])


def rig(width: int, height: int, *, yaws=(0.0, 100.0, -100.0, 180.0)) -> torch.Tensor:
    """An OPV2V-like rig of 4 cameras at the LiDAR origin -> lidar_to_image [4, 4, 4]."""
    f = 335.6 * width / 800.0
    k = torch.tensor([[f, 0, width / 2, 0], [0, f, height / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    mats = []
    for yaw in yaws:
        c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
        cam_to_lidar = torch.eye(4)
        cam_to_lidar[:2, :2] = torch.tensor([[c, -s], [s, c]])
        mats.append(k @ UE4_TO_OPENCV @ torch.linalg.inv(cam_to_lidar))
    return torch.stack(mats)


def small_config(**kw) -> EncoderConfig:
    base = dict(num_gaussians=96, embed_dim=32, num_blocks=2, feature_dim=16, backbone_channels=(8, 16, 16, 16),
                image_size=(64, 48))
    base.update(kw)
    return EncoderConfig(**base)


def _perturb_heads(model: GaussianEncoder) -> None:
    """Untrained heads are zero (an untrained block keeps its Gaussian); give them weights for the tests."""
    torch.manual_seed(0)
    with torch.no_grad():
        for block in model.blocks:
            block.head[-1].weight.normal_(0.0, 0.5)


def test_output_shapes_and_value_ranges() -> None:
    cfg = small_config()
    model = GaussianEncoder(cfg)
    _perturb_heads(model)
    images = torch.rand(2, 4, 3, 48, 64)
    out = model(images, rig(64, 48).expand(2, -1, -1, -1))
    assert len(out) == 2
    lo, hi = torch.tensor(cfg.range_min), torch.tensor(cfg.range_max)
    for g in out:
        assert g.means.shape == (96, 3) and g.semantics.shape == (96, 13)
        assert ((g.means >= lo) & (g.means <= hi)).all()
        assert ((g.scales >= 0.01) & (g.scales <= 1.8)).all()
        assert torch.allclose(g.rotations.norm(dim=-1), torch.ones(96), atol=1e-5) and (g.rotations[:, 0] >= 0).all()
        assert ((g.opacities > 0) & (g.opacities < 1)).all()
        assert (g.semantics[:, :12] >= 0).all() and (g.semantics[:, 12] == 0).all()
    assert not torch.allclose(out[0].means, out[1].means)  # different images, different Gaussians


def test_supported_sizes_and_bad_inputs() -> None:
    for p in (6400, 25600):
        model = GaussianEncoder(small_config(num_gaussians=p))
        assert model.anchor_means.shape == (p, 3)
    model = GaussianEncoder(small_config())
    with pytest.raises(ValueError, match=r"images must be \[B, N, 3, H, W\]"):
        model(torch.rand(4, 3, 48, 64), rig(64, 48)[None])
    with pytest.raises(ValueError, match=r"lidar_to_image must be \[1, 4, 4, 4\]"):
        model(torch.rand(1, 4, 3, 48, 64), rig(64, 48))


def test_keypoints_are_scaled_and_rotated_by_the_gaussian() -> None:
    model = GaussianEncoder(small_config(num_learned_points=1))
    block = model.blocks[0]
    means = torch.tensor([[[1.0, 2.0, -1.0]]])
    scales = torch.tensor([[[0.5, 0.2, 0.1]]])
    half = math.sqrt(0.5)
    rots = torch.tensor([[[half, 0.0, 0.0, half]]])  # 90 degrees about z: x -> y, y -> -x
    points = block.keypoints(torch.zeros(1, 1, 32), means, scales, rots)[0, 0]  # [8, 3]
    expected = torch.tensor([[1.0, 2.0, -1.0], [1.0, 2.5, -1.0], [1.0, 1.5, -1.0], [0.8, 2.0, -1.0],
                             [1.2, 2.0, -1.0], [1.0, 2.0, -0.9], [1.0, 2.0, -1.1]])
    assert torch.allclose(points[:7], expected, atol=1e-6)


def test_invalid_projections_are_masked() -> None:
    model = GaussianEncoder(small_config())
    _perturb_heads(model)
    behind = rig(64, 48)
    behind[:, 2] = torch.tensor([0.0, 0.0, 0.0, -1.0])  # depth -1 everywhere: nothing is in front of a camera
    a = model(torch.rand(1, 4, 3, 48, 64), behind[None])[0]
    b = model(torch.rand(1, 4, 3, 48, 64), behind[None])[0]
    for x, y in zip(a.as_tuple(), b.as_tuple()):
        assert torch.equal(x, y)  # the images cannot matter when no projection is valid
    c = model(torch.rand(1, 4, 3, 48, 64), rig(64, 48)[None])[0]
    assert not torch.allclose(a.means, c.means)


def test_images_of_another_size_are_resized_with_their_matrices() -> None:
    model = GaussianEncoder(small_config())
    images = torch.rand(1, 4, 3, 96, 128)
    l2i = rig(128, 96)[None]
    resized, scaled = model._to_trained_size(images, l2i)
    assert resized.shape == (1, 4, 3, 48, 64)
    assert torch.allclose(scaled, rig(64, 48)[None], atol=1e-5)


def test_tiny_overfit_loss_halves() -> None:
    """One frame, 40 steps of a one-block encoder: the encoder, splatting and loss train together, the image
    backbone included (it learns through the sampled features). One thread: tensors this small gain nothing from
    two, and on a loaded machine the second thread's waits cost more than its work."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        losses, moved = _overfit_tiny_frame()
    finally:
        torch.set_num_threads(threads)
    first, last = sum(losses[:5]) / 5, sum(losses[-5:]) / 5
    assert last < 0.5 * first, (first, last)
    assert moved


def _overfit_tiny_frame() -> tuple[list[float], bool]:
    """40 Adam steps on one frame -> (the losses, whether the backbone's first convolution moved)."""
    torch.manual_seed(0)
    grid = VoxelGrid(range_min=(-4.0, -4.0, -2.3), range_max=(4.0, 4.0, 0.9), shape=(20, 20, 8))
    cfg = small_config(num_gaussians=64, num_blocks=1, embed_dim=16, feature_dim=8, backbone_channels=(8, 8, 8, 8),
                       range_min=grid.range_min, range_max=grid.range_max, init_scale_m=0.4, max_step_m=1.0)
    model = GaussianEncoder(cfg)
    gt = torch.full(grid.shape, 13, dtype=torch.uint8)
    gt[:, :, 0] = 5  # road
    gt[:, 12:, 0] = 6  # sidewalk
    gt[4:9, 3:7, 1:4] = 8  # a vehicle
    images = torch.rand(1, 4, 3, 48, 64)
    l2i = rig(64, 48)[None]
    empty = EmptyGaussian(weight=model.empty_weight)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    stem = model.backbone.stem[0].weight.detach().clone()
    losses = []
    for _ in range(40):
        g = model(images, l2i)[0]
        loss = occupancy_loss(splat(g, grid, empty=empty, backend="torch"), gt)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    return losses, not torch.allclose(model.backbone.stem[0].weight, stem)


# --------------------------------------------------------------------------- the compiled inference path
# Tolerances of backend "numba" against eager torch, per Gaussian and field (max abs over its values).
# Both are float32 and sum in different orders: on the 60 frames of the default scenario every Gaussian
# stays within the tight bound (means <= 2.5e-5 m). A keypoint within rounding of an image border can be
# valid on one path and not on the other, which moves that Gaussian by up to about a millimetre (seen on
# 1 Gaussian of 6,400 in 1 frame of 75): at most FLIP_FRACTION of Gaussians may pass the tight bound, none
# the loose one.
TIGHT = {"means": 1e-4, "scales": 1e-4, "rotations": 1e-4, "opacities": 1e-5, "semantics": 2e-3}
LOOSE = {"means": 1e-2, "scales": 1e-2, "rotations": 1e-2, "opacities": 1e-3, "semantics": 5e-2}
FLIP_FRACTION = 1e-3
FIELDS = ("means", "scales", "rotations", "opacities", "semantics")


def _assert_close_to_eager(fast, eager) -> None:
    outside = torch.zeros(len(eager), dtype=torch.bool)
    for name, x, y in zip(FIELDS, fast.as_tuple(), eager.as_tuple()):
        err = (x - y).abs().reshape(len(eager), -1).amax(dim=1)  # [P]
        assert float(err.max()) <= LOOSE[name], (name, float(err.max()))
        outside |= err > TIGHT[name]
    assert float(outside.float().mean()) <= FLIP_FRACTION, int(outside.sum())


def _perturb_sampling(model: GaussianEncoder) -> None:
    """Learned offsets and sample weights far from their initial values: keypoints spread, weights peaked."""
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for block in model.blocks:
            for layer in (block.learned_offsets, block.sample_weights):
                layer.weight.copy_(torch.randn(layer.weight.shape, generator=gen) * 0.5)
                layer.bias.copy_(torch.randn(layer.bias.shape, generator=gen))


@pytest.mark.parametrize("batch", [1, 2])
def test_compiled_sampling_matches_the_torch_sample(batch: int) -> None:
    from vogs_cp_core._encoder_numba import pack_levels
    from vogs_cp_core.encoder import side_by_side

    model = GaussianEncoder(small_config(num_gaussians=500, init_scale_m=1.0)).eval()
    _perturb_sampling(model)
    gen = torch.Generator().manual_seed(2)
    images = torch.rand(batch, 4, 3, 48, 64, generator=gen)
    # Cameras 30 degrees apart: views overlap and the sides are seen by none. (At a camera's edge both
    # paths read bilinearly across into the next camera's column of the side-by-side map.)
    l2i = rig(64, 48, yaws=(0.0, 30.0, -30.0, 180.0)).expand(batch, -1, -1, -1)
    block = model.blocks[0]
    with torch.no_grad():
        levels = model.backbone(images.reshape(batch * 4, 3, 48, 64))
        feat, (means, scales, rots, _, _) = model._anchors(batch)
        feat = feat + torch.randn(feat.shape, generator=gen)
        points = block.keypoints(feat, means, scales, rots)
        eager = block.sample(feat, points, side_by_side(levels, 4), l2i, (48, 64))  # [B, P, Cf]
        packed = pack_levels(levels, 4)
        fast = block.sample_compiled(means, scales, rots, block.sampling_heads(feat), packed, l2i, (48, 64))
    assert fast.shape == eager.shape
    seen = eager.abs().sum(-1) > 0
    assert seen.float().mean() > 0.5 and not seen.all()  # some Gaussians are seen by no camera: zeros
    assert (fast[~seen] == 0).all()
    assert float((fast - eager).abs().max()) <= 2e-5 * float(eager.abs().max())


def test_the_parallel_kernel_gives_the_serial_kernels_result_to_the_bit() -> None:
    from vogs_cp_core._encoder_numba import pack_levels, sample_features

    model = GaussianEncoder(small_config(num_gaussians=300)).eval()
    _perturb_sampling(model)
    block = model.blocks[0]
    images = torch.rand(1, 4, 3, 48, 64, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        packed = pack_levels(model.backbone(images.reshape(4, 3, 48, 64)), 4)
        feat, (means, scales, rots, _, _) = model._anchors(1)
        learned, logits = block.sampling_heads(feat)
        args = dict(means=means, scales=scales, rots=rots, learned=learned, logits=logits, lidar_to_image=rig(64, 48)[None],
                    fixed_offsets=block.fixed_offsets, levels=packed, image_hw=(48, 64))
        serial = sample_features(**args, threads=1)
        assert serial.abs().sum() > 0
        for threads in (2, 3):
            assert torch.equal(sample_features(**args, threads=threads), serial)


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_invalid_projections_are_masked_on_both_backends(backend: str) -> None:
    model = GaussianEncoder(small_config()).eval()
    _perturb_heads(model)
    behind = rig(64, 48)
    behind[:, 2] = torch.tensor([0.0, 0.0, 0.0, -1.0])
    with torch.no_grad():
        a = model(torch.rand(1, 4, 3, 48, 64), behind[None], backend=backend)[0]
        b = model(torch.rand(1, 4, 3, 48, 64), behind[None], backend=backend)[0]
    for x, y in zip(a.as_tuple(), b.as_tuple()):
        assert torch.equal(x, y)


def test_the_shipped_encoder_on_a_real_frame_stays_within_tolerance_of_eager(town_frame) -> None:
    from vogs_cp.agents.checkpoints import load_encoder

    model = load_encoder()
    model.warm_up()
    for cav in town_frame.images:
        images, l2i = town_frame.images[cav], town_frame.lidar_to_image[cav]
        with torch.no_grad():
            assert model.choose_backend(images) == "numba"
            eager = model(images, l2i, backend="torch")[0]
            fast = model(images, l2i)[0]
        _assert_close_to_eager(fast, eager)


def _perturbed_model_and_input() -> tuple[GaussianEncoder, torch.Tensor, torch.Tensor]:
    """A small encoder with non-trivial heads and sampling weights, and one random 4-camera input."""
    model = GaussianEncoder(small_config()).eval()
    _perturb_heads(model)
    _perturb_sampling(model)
    return model, torch.rand(1, 4, 3, 48, 64), rig(64, 48)[None]


def test_the_compiled_path_sees_parameter_updates() -> None:
    """It keeps the first block's image-independent inputs between calls: an optimiser step or a
    load_state_dict must reach them."""
    model, images, l2i = _perturbed_model_and_input()
    with torch.no_grad():
        before = model(images, l2i, backend="numba")[0]
        model.blocks[0].param_embed[-1].bias.add_(0.5)  # in place, as an optimiser step
        _assert_close_to_eager(model(images, l2i, backend="numba")[0], model(images, l2i, backend="torch")[0])
        other = GaussianEncoder(small_config()).eval()
        model.load_state_dict(other.state_dict())
        _assert_close_to_eager(model(images, l2i, backend="numba")[0], other(images, l2i, backend="torch")[0])
    assert not torch.allclose(before.means, model(images, l2i, backend="torch")[0].means)


def test_a_smaller_architecture_runs_both_paths_alike() -> None:
    """The size options bench/model.py times (a narrower feed-forward, a depthwise-separable backbone):
    every 3 x 3 convolution past the stem becomes depthwise then pointwise, and the compiled path stays
    within the eager path's tolerance."""
    from torch import nn

    model = GaussianEncoder(small_config(ffn_ratio=1, depthwise_backbone=True)).eval()
    _perturb_heads(model)
    _perturb_sampling(model)
    assert model.blocks[0].ffn[0].out_features == model.cfg.embed_dim
    convs = [m for m in model.backbone.modules() if isinstance(m, nn.Conv2d) and m.kernel_size == (3, 3)]
    full = [m for m in convs if m.groups == 1]
    assert [m.in_channels for m in full] == [3]  # the stem alone
    assert all(m.groups == m.in_channels == m.out_channels for m in convs if m not in full)
    assert sum(p.numel() for p in model.parameters()) < sum(p.numel() for p in GaussianEncoder(small_config()).parameters())
    images, l2i = torch.rand(1, 4, 3, 48, 64), rig(64, 48)[None]
    with torch.no_grad():
        _assert_close_to_eager(model(images, l2i, backend="numba")[0], model(images, l2i, backend="torch")[0])


def test_backend_choice() -> None:
    model = GaussianEncoder(small_config())
    images = torch.rand(1, 4, 3, 48, 64)
    assert model.choose_backend(images) == "torch"  # gradients wanted: the differentiable path
    with torch.no_grad():
        assert model.choose_backend(images) == "numba"
        assert model.choose_backend(images, "torch") == "torch"
    frozen = GaussianEncoder(small_config()).requires_grad_(False)
    assert frozen.choose_backend(images) == "numba"
    assert frozen.choose_backend(images.requires_grad_()) == "torch"
    with pytest.raises(ValueError, match="backend 'numba' is forward only"):
        model(images, rig(64, 48)[None], backend="numba")
    with pytest.raises(ValueError, match="encoder backend must be one of"):
        model(images, rig(64, 48)[None], backend="onnx")
    out = model(images, rig(64, 48)[None])[0]  # auto with gradients: torch, and backward works
    out.means.sum().backward()
    assert model.anchor_means.grad is not None and model.anchor_means.grad.abs().sum() > 0


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device: the eager path on CUDA is not tested here")
def test_eager_on_cuda_agrees_with_the_compiled_path_on_cpu() -> None:
    model, images, l2i = _perturbed_model_and_input()
    with torch.no_grad():
        fast = model(images, l2i, backend="numba")[0]
        gpu = model.cuda()(images.cuda(), l2i.cuda())[0].to("cpu")
        assert model.choose_backend(images.cuda()) == "torch"
    for x, y in zip(fast.as_tuple(), gpu.as_tuple()):
        assert torch.allclose(x, y, rtol=1e-3, atol=1e-3)


def test_the_compiled_residual_layer_norm_matches_torch() -> None:
    from torch import nn

    from vogs_cp_core._encoder_numba import add_layer_norm

    gen = torch.Generator().manual_seed(4)
    norm = nn.LayerNorm(64)
    with torch.no_grad():
        norm.weight.copy_(torch.rand(64, generator=gen) + 0.5)
        norm.bias.copy_(torch.randn(64, generator=gen))
        x, y = torch.randn(2, 300, 64, generator=gen) * 3, torch.randn(2, 300, 64, generator=gen)
        bias = torch.randn(64, generator=gen)
        got = add_layer_norm(x, y, bias, norm)
        assert got.shape == x.shape
        assert float((got - norm(x + (y + bias))).abs().max()) < 1e-5
        # a strided input gives the same as its contiguous copy
        wide = torch.randn(2, 300, 128, generator=gen)
        assert torch.equal(add_layer_norm(wide[..., :64], y, bias, norm), add_layer_norm(wide[..., :64].contiguous(), y, bias, norm))


def test_the_full_warm_up_projects_into_every_camera_and_changes_no_output(town_frame) -> None:
    from vogs_cp.agents.checkpoints import load_encoder
    from vogs_cp_core.encoder import blank_cameras

    l2i = blank_cameras(4, 192, 144)
    ahead = [torch.tensor([10.0, 0.0, 0.0, 1.0]), torch.tensor([0.0, 10.0, 0.0, 1.0]),
             torch.tensor([-10.0, 0.0, 0.0, 1.0]), torch.tensor([0.0, -10.0, 0.0, 1.0])]
    for n, point in enumerate(ahead):  # camera n looks out at yaw n * 90 degrees: that point is its centre
        u, v, d = (l2i[n].double() @ point.double())[:3]
        assert d > 0 and torch.allclose(torch.stack((u / d, v / d)), torch.tensor([96.0, 72.0], dtype=torch.float64))
    cav = next(iter(town_frame.images))
    images, cams = town_frame.images[cav], town_frame.lidar_to_image[cav]
    cold = load_encoder()
    cold.warm_up()
    warm = load_encoder()
    warm.warm_up(full=True)
    with torch.no_grad():
        for x, y in zip(cold(images, cams)[0].as_tuple(), warm(images, cams)[0].as_tuple()):
            assert torch.equal(x, y)


def test_the_compiled_refinement_matches_the_torch_refine() -> None:
    """Head outputs from tiny to saturating (tanh and sigmoids at their limits, quaternions near zero
    length): means, scales, rotations and opacities within float32 rounding of refine's, semantics the same."""
    block = GaussianEncoder(small_config(num_gaussians=400)).blocks[0].eval()
    _perturb_heads_of(block)
    gen = torch.Generator().manual_seed(5)
    p = 400
    state = (torch.rand(1, p, 3, generator=gen) * 30 - 15, torch.rand(1, p, 3, generator=gen) * 1.79 + 0.01,
             torch.nn.functional.normalize(torch.randn(1, p, 4, generator=gen), dim=-1),
             torch.rand(1, p, generator=gen), torch.cat((torch.rand(1, p, 12, generator=gen) * 20, torch.zeros(1, p, 1)), -1))
    feat = torch.randn(1, p, block.cfg.embed_dim, generator=gen) * torch.logspace(-3, 2, p)[None, :, None]
    with torch.no_grad():
        got, want = block.refine_compiled(feat, state), block.refine(feat, state)
    for name, x, y, tol in zip(("means", "scales", "rotations", "opacities", "semantics"), got, want,
                               (2e-6, 2e-6, 1e-6, 1e-6, 0.0)):
        assert x.shape == y.shape, name
        assert float((x - y).abs().max()) <= tol, (name, float((x - y).abs().max()))


def _perturb_heads_of(block) -> None:
    torch.manual_seed(0)
    with torch.no_grad():
        block.head[-1].weight.normal_(0.0, 0.5)
        block.head[-1].bias.normal_(0.0, 2.0)


def test_channels_last_images_are_normalised_to_the_bit() -> None:
    """An agent's images are HWC pixels permuted (channels-last); their fast normalisation gives the
    broadcast formula's values exactly, and other layouts take the formula itself."""
    from vogs_cp_core.backbone import ImageBackbone

    backbone = ImageBackbone(channels=(8, 16, 16, 16), out_channels=16)
    with torch.no_grad():
        backbone.mean.copy_(torch.tensor([0.4, 0.5, 0.6]).view(1, 3, 1, 1))
        backbone.std.copy_(torch.tensor([0.2, 0.25, 0.3]).view(1, 3, 1, 1))
    hwc = torch.rand(2, 48, 64, 3)
    images = hwc.permute(0, 3, 1, 2)
    assert images.is_contiguous(memory_format=torch.channels_last)
    want = (images - backbone.mean) / backbone.std
    assert torch.equal(backbone.normalize(images), want)
    assert torch.equal(backbone.normalize(images.contiguous()), want)


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_refining_selected_anchors_gives_their_gaussians_of_the_whole_set(backend: str) -> None:
    """forward(select=) refines those anchors alone: each Gaussian depends on nothing of the others, so
    both paths give the whole set's rows within float32 rounding (torch's elementwise loops take a
    row's values through their vector or their scalar tail depending on where it falls)."""
    model, images, l2i = _perturbed_model_and_input()
    mask = torch.rand(model.cfg.num_gaussians, generator=torch.Generator().manual_seed(2)) < 0.4
    with torch.no_grad():
        whole = model(images, l2i, backend=backend)[0]
        part = model(images, l2i, backend=backend, select=mask)[0]
        by_index = model.gaussians_from(model.image_features(images, l2i, backend=backend),
                                        select=mask.nonzero().squeeze(1).flip(0))[0]
    assert len(part) == int(mask.sum()) == len(by_index)
    for x, y, z in zip(part.as_tuple(), whole[mask].as_tuple(), by_index.as_tuple()):
        assert torch.allclose(x, y, rtol=1e-6, atol=1e-6)
        assert torch.equal(x, z)  # indices in any order: anchor order out
    with torch.no_grad():
        none = model(images, l2i, backend=backend, select=torch.zeros_like(mask))[0]
    assert len(none) == 0 and none.dtype == whole.dtype  # no anchor selected: an empty set
    with pytest.raises(ValueError, match="bool mask"):
        model(images, l2i, select=mask[:-1])
    with pytest.raises(ValueError, match="outside"):
        model(images, l2i, select=torch.tensor([0, model.cfg.num_gaussians]))


def test_a_gaussian_ends_within_reach_of_its_anchor() -> None:
    """reach_m bounds how far on each axis a mean moves from its anchor over all blocks (heads that
    push every step to its limit): what a sender's culling of anchors relies on."""
    model, images, l2i = _perturbed_model_and_input()
    with torch.no_grad():
        for block in model.blocks:
            block.head[-1].bias[:3].fill_(50.0)  # tanh saturated: a full step each block
        g = model(images, l2i)[0]
    moved = (g.means - model.anchor_positions()).abs()
    assert float(moved.max()) <= model.reach_m + 1e-5
    assert model.reach_m == model.cfg.num_blocks * model.cfg.max_step_m
    assert float(moved.max()) > 0.9 * model.reach_m  # the bound is reached, not loose


def test_a_sender_refining_only_the_anchors_its_receiver_can_get_sends_the_same_packet(town_frame) -> None:
    """The shipped encoder on a real frame: a sender that refines only the anchors reaching the ego's ROI
    (agents/runtime/encoding.py) packages the same Gaussians as from its whole set."""
    import numpy as np

    from vogs_cp import protocol
    from vogs_cp.agents.runtime.models import LearnedEncoder
    from vogs_cp.agents.runtime.sender import Sender

    encoder, grid = LearnedEncoder(), VoxelGrid()
    anchors, reach = encoder.anchors()
    ego = town_frame.ego_id
    receiver = protocol.PoseBeacon(ego, 0, 0, town_frame.lidar_to_world[ego].numpy(), grid.range_min,
                                   grid.range_max, {})
    sender = Sender("s", grid, protocol.CodecSpec("f32"), "confidence", 0, 70.0, (0.0, 0.0))
    for cav in town_frame.images:
        if cav == ego:
            continue
        pose = town_frame.lidar_to_world[cav]
        with torch.no_grad():
            features = encoder.model.image_features(town_frame.images[cav], town_frame.lidar_to_image[cav])
        needed = sender.needed_anchors(pose, [receiver], anchors, reach)
        assert 0 < int(needed.sum()) < len(anchors)
        whole = sender.package(0, pose, encoder.finish(features).gaussians, receiver)
        part = sender.package(0, pose, encoder.finish(features, needed).gaussians, receiver)
        assert part.record.n_gaussians == whole.record.n_gaussians > 0
        for x, y in zip(protocol.decode(part.data).gaussians.as_tuple(), protocol.decode(whole.data).gaussians.as_tuple()):
            assert torch.allclose(x, y, rtol=1e-6, atol=1e-6)
        far = protocol.PoseBeacon(ego, 0, 0, (town_frame.lidar_to_world[ego] @ torch.tensor(
            np.diag([1.0, 1.0, 1.0, 1.0]) + np.eye(4, k=3) * 500.0)).numpy(), grid.range_min, grid.range_max, {})
        assert not bool(sender.needed_anchors(pose, [far], anchors, reach).any())  # out of range: none
