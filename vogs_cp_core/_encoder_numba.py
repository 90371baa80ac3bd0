"""The compiled feature sampling of the encoder's refinement blocks (numba, float32, CPU, no autograd).

One loop over the Gaussians does all of ``encoder._RefineBlock.keypoints`` and ``sample``: keypoints
from the Gaussian's mean, scale, rotation and learned offsets; their projection into every camera; the
validity mask; the softmax over the valid (camera, level, keypoint) logits; the bilinear sampling of
every level (``grid_sample``, align_corners=False, zero padding) and the weighted sum. Nothing of size
[P, N, K] or [V, C] is ever written out: the torch path's gathers, ``grid_sample`` and ``index_add``
were three quarters of the encoder's time. Feature maps are channels-last, the cameras side by side as
in the torch path (a keypoint at the edge of one camera reads the neighbouring camera's first column,
as there), so one bilinear read is 4 contiguous runs of Cf floats.

A Gaussian's sum depends on its own inputs only, in a fixed order, so the parallel kernel (one task per
range of Gaussians) gives the serial kernel's result to the bit, at any thread count.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
import torch
from torch import Tensor

# Importing it selects the workqueue threading layer (see there) before any parallel kernel runs here;
# its lock is the process's one lock on that layer.
from vogs_cp_core._splat_numba import _PARALLEL_LOCK, use_workqueue_threading

f32 = np.float32
_ZERO, _ONE, _HALF, _TWO, _THREE = f32(0.0), f32(1.0), f32(0.5), f32(2.0), f32(3.0)
_MIN_DEPTH, _DEPTH_CLAMP, _NORM_CLAMP = f32(0.1), f32(1e-3), f32(1e-12)
_TASKS_PER_THREAD = 8
# Fused multiply-adds only: no reordering of sums, no assumptions about inf or NaN.
_FASTMATH = {"contract"}


@numba.njit(cache=True, nogil=True, boundscheck=False, inline="always")
def _floor(x):
    # int(math.floor(x)) of a float32 without numba's call into its helper library (5 % of the kernel)
    # and without a float64 comparison (another 8 %).
    t = int(x)
    return t - 1 if x < f32(t) else t


@numba.njit(cache=True, nogil=True, boundscheck=False, inline="always")
def _tap(x, y, height, width, w):
    # One bilinear tap at integer pixel (x, y): (pixel index, weight), weight 0 outside the map (a valid
    # pixel is read then, so that the four taps go through one branch-free loop).
    if x < 0 or x >= width or y < 0 or y >= height:
        return 0, _ZERO
    return y * width + x, w


@numba.njit(cache=True, nogil=True, boundscheck=False, fastmath=_FASTMATH, inline="always")
def _bilinear_add(fmaps, b, base, height, width, ix, iy, weight, acc):
    # acc [C] += weight * the bilinear read at pixel (ix, iy) (pixel centres at integers) of the map
    # fmaps[b, base:base + height * width] [height * width, C]; taps outside the map read 0.
    x0 = _floor(ix)
    y0 = _floor(iy)
    fx = ix - f32(x0)
    fy = iy - f32(y0)
    p00, w00 = _tap(x0, y0, height, width, weight * ((_ONE - fy) * (_ONE - fx)))
    p01, w01 = _tap(x0 + 1, y0, height, width, weight * ((_ONE - fy) * fx))
    p10, w10 = _tap(x0, y0 + 1, height, width, weight * (fy * (_ONE - fx)))
    p11, w11 = _tap(x0 + 1, y0 + 1, height, width, weight * (fy * fx))
    p00, p01, p10, p11 = p00 + base, p01 + base, p10 + base, p11 + base
    for c in range(acc.shape[0]):
        acc[c] += (w00 * fmaps[b, p00, c] + w01 * fmaps[b, p01, c]) + (w10 * fmaps[b, p10, c] + w11 * fmaps[b, p11, c])


@numba.njit(cache=True, nogil=True, boundscheck=False, fastmath=_FASTMATH)
def _rows(p0, p1, means, scales, rots, learned, logits, l2i, fixed, fmaps, level_base, level_h, level_w,
          h_img, w_img, out):
    # The sampled features out[b, p] [Cf] of Gaussians p in [p0, p1) of every batch element b.
    nb = means.shape[0]
    n_cams = l2i.shape[1]
    n_fixed = fixed.shape[0]
    n_points = n_fixed + learned.shape[2] // 3
    n_levels = level_base.shape[0]
    channels = out.shape[2]
    cam_of = np.empty(n_cams * n_points, dtype=np.int64)
    point_of = np.empty(n_cams * n_points, dtype=np.int64)
    us = np.empty(n_cams * n_points, dtype=np.float32)
    vs = np.empty(n_cams * n_points, dtype=np.float32)
    weights = np.empty((n_cams * n_points, n_levels), dtype=np.float32)
    acc = np.empty(channels, dtype=np.float32)
    local = np.empty(3, dtype=np.float32)
    for b in range(nb):
        for p in range(p0, p1):
            qw, qx, qy, qz = rots[b, p, 0], rots[b, p, 1], rots[b, p, 2], rots[b, p, 3]
            norm = max(math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz), _NORM_CLAMP)
            qw, qx, qy, qz = qw / norm, qx / norm, qy / norm, qz / norm
            r00, r01, r02 = _ONE - _TWO * (qy * qy + qz * qz), _TWO * (qx * qy - qw * qz), _TWO * (qx * qz + qw * qy)
            r10, r11, r12 = _TWO * (qx * qy + qw * qz), _ONE - _TWO * (qx * qx + qz * qz), _TWO * (qy * qz - qw * qx)
            r20, r21, r22 = _TWO * (qx * qz - qw * qy), _TWO * (qy * qz + qw * qx), _ONE - _TWO * (qx * qx + qy * qy)
            n_valid = 0
            for k in range(n_points):
                for a in range(3):
                    if k < n_fixed:
                        off = fixed[k, a]
                    else:
                        off = learned[b, p, (k - n_fixed) * 3 + a] * _THREE
                    local[a] = off * scales[b, p, a]
                px = means[b, p, 0] + (r00 * local[0] + r01 * local[1] + r02 * local[2])
                py = means[b, p, 1] + (r10 * local[0] + r11 * local[1] + r12 * local[2])
                pz = means[b, p, 2] + (r20 * local[0] + r21 * local[1] + r22 * local[2])
                for n in range(n_cams):
                    depth = l2i[b, n, 2, 0] * px + l2i[b, n, 2, 1] * py + l2i[b, n, 2, 2] * pz + l2i[b, n, 2, 3]
                    if not depth > _MIN_DEPTH:
                        continue
                    d = max(depth, _DEPTH_CLAMP)
                    u = (l2i[b, n, 0, 0] * px + l2i[b, n, 0, 1] * py + l2i[b, n, 0, 2] * pz + l2i[b, n, 0, 3]) / d
                    v = (l2i[b, n, 1, 0] * px + l2i[b, n, 1, 1] * py + l2i[b, n, 1, 2] * pz + l2i[b, n, 1, 3]) / d
                    if u >= _ZERO and u < w_img and v >= _ZERO and v < h_img:
                        cam_of[n_valid], point_of[n_valid] = n, k
                        us[n_valid], vs[n_valid] = u, v
                        n_valid += 1
            for c in range(channels):
                acc[c] = _ZERO
            if n_valid > 0:
                # Softmax over the valid (camera, level, keypoint) logits, laid out [N, L, K].
                top = f32(-np.inf)
                for i in range(n_valid):
                    for lv in range(n_levels):
                        weights[i, lv] = logits[b, p, (cam_of[i] * n_levels + lv) * n_points + point_of[i]]
                        top = max(top, weights[i, lv])
                total = _ZERO
                for i in range(n_valid):
                    for lv in range(n_levels):
                        weights[i, lv] = f32(math.exp(weights[i, lv] - top))
                        total += weights[i, lv]
                for i in range(n_valid):
                    n = cam_of[i]
                    # As grid_sample on the side-by-side map: normalised x of camera n, then pixels.
                    gx = (f32(n) + us[i] / w_img) / f32(n_cams) * _TWO - _ONE
                    gy = vs[i] / h_img * _TWO - _ONE
                    for lv in range(n_levels):
                        weight = weights[i, lv] / total
                        ix = ((gx + _ONE) * f32(level_w[lv]) - _ONE) * _HALF
                        iy = ((gy + _ONE) * f32(level_h[lv]) - _ONE) * _HALF
                        _bilinear_add(fmaps, b, level_base[lv], level_h[lv], level_w[lv], ix, iy, weight, acc)
            for c in range(channels):
                out[b, p, c] = acc[c]


@numba.njit(cache=True, parallel=True, nogil=True, boundscheck=False)
def sample_parallel(means, scales, rots, learned, logits, l2i, fixed, fmaps, level_base, level_h, level_w,
                    h_img, w_img, bounds, out):
    # bounds [T + 1]: Gaussian ranges, one task each.
    for t in numba.prange(bounds.shape[0] - 1):
        _rows(bounds[t], bounds[t + 1], means, scales, rots, learned, logits, l2i, fixed, fmaps, level_base,
              level_h, level_w, h_img, w_img, out)
    return out


@numba.njit(cache=True, nogil=True, boundscheck=False)
def sample_serial(means, scales, rots, learned, logits, l2i, fixed, fmaps, level_base, level_h, level_w,
                  h_img, w_img, bounds, out):
    # The one-thread kernel: no threading layer, so two Python threads may run it at once.
    _rows(bounds[0], bounds[-1], means, scales, rots, learned, logits, l2i, fixed, fmaps, level_base, level_h,
          level_w, h_img, w_img, out)
    return out


@dataclass(frozen=True)
class PackedLevels:
    """The backbone's levels for the kernel. fmaps [B, S, Cf] float32: per level the channels-last
    side-by-side map [h, N * w, Cf] with its pixels flattened, the levels concatenated; base, height,
    width [L] int64: the level's first pixel in fmaps, its height and its side-by-side width."""

    fmaps: np.ndarray  # [B, S, Cf]
    base: np.ndarray  # [L]
    height: np.ndarray  # [L]
    width: np.ndarray  # [L]
    channels: int


def pack_levels(levels: list[Tensor], num_cameras: int) -> PackedLevels:
    """Backbone levels, each [B * N, Cf, h, w] -> PackedLevels."""
    bn, channels = levels[0].shape[:2]
    b = bn // num_cameras
    parts, base, heights, widths, at = [], [], [], [], 0
    for f in levels:
        h, w = f.shape[-2:]
        # [B * N, Cf, h, w] -> [B, h, N, w, Cf]: row y of the side-by-side map is camera 0's row, camera 1's...
        parts.append(f.detach().view(b, num_cameras, channels, h, w).permute(0, 3, 1, 4, 2).reshape(b, -1, channels))
        base.append(at)
        heights.append(h)
        widths.append(num_cameras * w)
        at += h * num_cameras * w
    fmaps = torch.cat(parts, dim=1).to(torch.float32).contiguous().numpy()  # [B, S, Cf]
    as_int = lambda v: np.asarray(v, dtype=np.int64)  # noqa: E731
    return PackedLevels(fmaps, as_int(base), as_int(heights), as_int(widths), int(channels))


def sample_features(
    *,
    means: Tensor,  # [B, P, 3] LiDAR frame
    scales: Tensor,  # [B, P, 3]
    rots: Tensor,  # [B, P, 4] (normalised here)
    learned: Tensor,  # [B, P, Kl * 3] tanh of the learned-offset layer's output
    logits: Tensor,  # [B, P, N * L * K] the sample-weight layer's output, laid out [N, L, K]
    lidar_to_image: Tensor,  # [B, N, 4, 4] to pixels of the [H, W] input images
    fixed_offsets: Tensor,  # [Kf, 3]
    levels: PackedLevels,
    image_hw: tuple[int, int],
    threads: int = 1,
) -> Tensor:
    """The torch path's ``sample(feat, keypoints(feat, ...), ...)`` -> [B, P, Cf] float32, computed by the
    compiled kernel; ``threads`` > 1 runs the parallel kernel."""
    b, p, _ = means.shape
    arrays = [np.ascontiguousarray(t.detach().to(torch.float32).numpy())
              for t in (means, scales, rots, learned, logits, lidar_to_image, fixed_offsets)]
    out = np.empty((b, p, levels.channels), dtype=np.float32)
    args = (*arrays, levels.fmaps, levels.base, levels.height, levels.width, f32(image_hw[0]), f32(image_hw[1]))
    threads = max(1, min(threads, numba.config.NUMBA_NUM_THREADS))
    tasks = 1 if threads == 1 else min(p, _TASKS_PER_THREAD * threads)
    bounds = np.linspace(0, p, tasks + 1).round().astype(np.int64)
    if threads == 1:
        sample_serial(*args, bounds, out)
    else:
        use_workqueue_threading()
        with _PARALLEL_LOCK:
            numba.set_num_threads(threads)
            sample_parallel(*args, bounds, out)
    return torch.from_numpy(out)


# --------------------------------------------------------------------------- a block's update
# On this kind of CPU a pass over a [6400, 64] float32 tensor costs a few tenths of a millisecond (it
# lives in L3, not L2), and torch's residual sum then layer norm makes three: one compiled loop does both
# in about a third of their time. (The refinement of the Gaussians as a compiled loop was slower than
# torch's vectorised transcendentals: it stays torch.)


@numba.njit(cache=True, nogil=True, boundscheck=False, fastmath={"contract", "reassoc"})
def residual_layer_norm(x, y, bias, gamma, beta, eps, out):
    # out [R, C] = LayerNorm(x + (y + bias)) with weight gamma and bias beta [C] (torch's biased variance).
    rows, channels = x.shape
    inv_c = _ONE / f32(channels)
    for r in range(rows):
        mean = _ZERO
        for c in range(channels):
            v = x[r, c] + (y[r, c] + bias[c])
            out[r, c] = v
            mean += v
        mean *= inv_c
        var = _ZERO
        for c in range(channels):
            d = out[r, c] - mean
            var += d * d
        inv = _ONE / f32(math.sqrt(var * inv_c + eps))
        for c in range(channels):
            out[r, c] = (out[r, c] - mean) * inv * gamma[c] + beta[c]
    return out


def _rows_of(t: Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().to(torch.float32).numpy()).reshape(-1, t.shape[-1])


def add_layer_norm(x: Tensor, y: Tensor, bias: Tensor, norm: torch.nn.LayerNorm) -> Tensor:
    """``norm(x + (y + bias))`` over the last dimension of x, y [..., C] (float32, CPU, no autograd)."""
    shape = x.shape
    xs, ys = _rows_of(x), _rows_of(y)
    out = np.empty_like(xs)
    vector = lambda t: t.detach().to(torch.float32).numpy()  # noqa: E731
    residual_layer_norm(xs, ys, vector(bias), vector(norm.weight), vector(norm.bias), f32(norm.eps), out)
    return torch.from_numpy(out).view(shape)


@numba.njit(cache=True, nogil=True, boundscheck=False, inline="always")
def _sigmoid_moved(x, d, lo, hi):
    # sigmoid(logit(x) + d) of x clamped to [lo, hi] (encoder._inverse_sigmoid's clamp), as
    # x / (x + (1 - x) exp(-d)): one exp instead of torch's log, exp and divisions.
    x = min(max(x, lo), hi)
    return x / (x + (_ONE - x) * f32(math.exp(-d)))


@numba.njit(cache=True, nogil=True, boundscheck=False, inline="always")
def _tanh(x):
    # 1 - 2 / (exp(2x) + 1): one exp (libm's tanhf took twice as long); exact at +-inf, about 6e-8 off
    # near 0.
    return _ONE - _TWO / (f32(math.exp(_TWO * x)) + _ONE)


@numba.njit(cache=True, nogil=True, boundscheck=False)
def refine_geometry(delta, means, scales, rots, opa, step, lo, hi, scale_min, scale_span, clamp_lo, clamp_hi,
                    out_means, out_scales, out_rots, out_opa):
    # The geometric half of _RefineBlock.refine, one row per Gaussian: delta [R, >= 11] the head's output
    # (mean 0:3, scale 3:6, rotation 6:10, opacity 10), state [R, 3], [R, 3], [R, 4], [R] -> out_*.
    for r in range(delta.shape[0]):
        for a in range(3):
            m = means[r, a] + _tanh(delta[r, a]) * step
            out_means[r, a] = max(min(m, hi[a]), lo[a])
            unit = _sigmoid_moved((scales[r, a] - scale_min) / scale_span, delta[r, 3 + a], clamp_lo, clamp_hi)
            out_scales[r, a] = scale_min + scale_span * unit
        norm = _ZERO
        for a in range(4):
            q = rots[r, a] + delta[r, 6 + a]
            out_rots[r, a] = q
            norm += q * q
        norm = max(f32(math.sqrt(norm)), _NORM_CLAMP)
        for a in range(4):
            out_rots[r, a] = out_rots[r, a] / norm
        out_opa[r] = _sigmoid_moved(opa[r], delta[r, 10], clamp_lo, clamp_hi)


def refine_gaussians(delta: Tensor, state: tuple[Tensor, ...], *, step_m: float, lo: Tensor, hi: Tensor,
                     scale_min: float, scale_max: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """(means, scales, rotations, opacities) of ``_RefineBlock.refine`` from the head's output delta
    [..., >= 11] and the state's first four tensors, in one pass (float32, CPU, no autograd): the torch
    ops ran over strided slices of delta, which its elementwise loops do not vectorise."""
    lead = delta.shape[:-1]
    d = _rows_of(delta)
    means, scales, rots = (_rows_of(t) for t in state[:3])
    opa = np.ascontiguousarray(state[3].detach().to(torch.float32).numpy()).reshape(-1)
    out = (np.empty_like(means), np.empty_like(scales), np.empty_like(rots), np.empty_like(opa))
    vec = lambda t: np.ascontiguousarray(t.detach().to(torch.float32).numpy())  # noqa: E731
    refine_geometry(d, means, scales, rots, opa, f32(step_m), vec(lo), vec(hi), f32(scale_min),
                    f32(scale_max - scale_min), f32(1e-4), f32(1 - 1e-4), *out)
    m, s, q, o = (torch.from_numpy(a) for a in out)
    return m.view(*lead, 3), s.view(*lead, 3), q.view(*lead, 4), o.view(lead)


def warm_up(*, threads: int = 1) -> None:
    """Compile (or load from the cache) the kernel that sample_features runs with this many threads, and
    the block update's."""
    n_cams, n_levels, n_points = 4, 2, 8
    levels = pack_levels([torch.zeros(n_cams, 2, 4, 4), torch.zeros(n_cams, 2, 2, 2)], n_cams)
    sample_features(
        means=torch.zeros(1, 1, 3), scales=torch.ones(1, 1, 3), rots=torch.tensor([[[1.0, 0.0, 0.0, 0.0]]]),
        learned=torch.zeros(1, 1, 3), logits=torch.zeros(1, 1, n_cams * n_levels * n_points),
        lidar_to_image=torch.eye(4).expand(1, n_cams, 4, 4), fixed_offsets=torch.zeros(n_points - 1, 3),
        levels=levels, image_hw=(16, 16), threads=threads,
    )
    with torch.no_grad():
        add_layer_norm(torch.zeros(1, 1, 4), torch.zeros(1, 1, 4), torch.zeros(4), torch.nn.LayerNorm(4))
        refine_gaussians(torch.zeros(1, 1, 23), (torch.zeros(1, 1, 3), torch.ones(1, 1, 3), torch.ones(1, 1, 4),
                                                torch.full((1, 1), 0.5)),
                         step_m=1.0, lo=-torch.ones(3), hi=torch.ones(3), scale_min=0.01, scale_max=1.8)
