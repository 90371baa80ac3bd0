"""Benchmarks of the learned model: encoder forward per CAV frame, cross-agent fusion forward, and one
fusion training step (loss forward + backward) through the learned stage's cached frame against splatting
the whole fused set.

Prints one JSON object per line: {"metric", "value", "unit", ...context}. Figures depend on the load of
the machine; compare them as ratios within one run.

    python bench/model.py [--repeats 5] [--image-size 192x144]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time

import torch

from vogs_cp_core import Gaussians, random_quaternions
from vogs_cp_core.encoder import EncoderConfig, GaussianEncoder
from vogs_cp_core.fusion import CrossAgentFusion


def _rig(width: int, height: int) -> torch.Tensor:
    """OPV2V-like lidar_to_image [4, 4, 4]: cameras at yaw 0, 100, -100, 180 degrees."""
    f = 335.6 * width / 800.0
    k = torch.tensor([[f, 0, width / 2, 0], [0, f, height / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    axes = torch.tensor([[0.0, 1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]])
    mats = []
    for yaw in (0.0, 100.0, -100.0, 180.0):
        c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
        pose = torch.eye(4)
        pose[:2, :2] = torch.tensor([[c, -s], [s, c]])
        mats.append(k @ axes @ torch.linalg.inv(pose))
    return torch.stack(mats)


def _median_ms(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return sorted(times)[len(times) // 2]


def _encoder() -> tuple[GaussianEncoder, str]:
    from vogs_cp.agents.checkpoints import load_encoder, shipped_checkpoint

    if shipped_checkpoint() is not None:
        return load_encoder(), "shipped"
    return GaussianEncoder(EncoderConfig()).eval(), "default-config-untrained"


def _random_gaussians(n: int, *, seed: int) -> Gaussians:
    gen = torch.Generator().manual_seed(seed)
    means = torch.rand(n, 3, generator=gen) * torch.tensor([40.0, 40.0, 3.2]) + torch.tensor([-20.0, -20.0, -2.3])
    sem = torch.rand(n, 13, generator=gen) * 10
    sem[:, 12] = 0
    return Gaussians(means, torch.rand(n, 3, generator=gen) * 0.5 + 0.05, random_quaternions(n, generator=gen),
                     torch.rand(n, generator=gen), sem)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    cores = os.cpu_count() or 1
    model, source = _encoder()
    w, h = model.cfg.image_size
    images, l2i = torch.rand(1, 4, 3, h, w), _rig(w, h)[None]
    thread_counts = sorted({1, cores})
    for threads in thread_counts:
        torch.set_num_threads(threads)
        with torch.no_grad():
            ms = _median_ms(lambda: model(images, l2i), args.repeats)
        print(json.dumps({"metric": "encoder_forward_ms", "value": round(ms, 1), "unit": "ms", "threads": threads,
                          "cores": cores, "n_gaussians": model.cfg.num_gaussians, "cameras": 4,
                          "image_size": f"{w}x{h}", "weights": source}))
    ego = _random_gaussians(25_600, seed=1)
    received = Gaussians.cat([_random_gaussians(12_000, seed=2 + i) for i in range(3)])
    fusion = CrossAgentFusion().eval()
    for threads in thread_counts:
        torch.set_num_threads(threads)
        with torch.no_grad():
            ms = _median_ms(lambda: fusion(ego, received), args.repeats)
            changed = int(fusion.fuse(ego, received).changed.sum())
        print(json.dumps({"metric": "fusion_forward_ms", "value": round(ms, 1), "unit": "ms", "threads": threads,
                          "cores": cores, "n_ego": 25_600, "n_received": 36_000, "ego_with_neighbours": changed,
                          "radius_m": fusion.radius, "max_neighbors": fusion.max_neighbors}))

    _fusion_train_step(thread_counts, cores, args.repeats)


def _fusion_train_step(thread_counts: list[int], cores: int, repeats: int) -> None:
    """Loss forward + backward of one frame (6,400 ego + 2 x 6,400 received Gaussians, the shipped size)."""
    from vogs_cp.agents.tools.training import cache_fusion_frame, fused_logits
    from vogs_cp_core import VoxelGrid
    from vogs_cp_core.losses import occupancy_loss
    from vogs_cp_core.splatting import EmptyGaussian, splat

    grid, empty = VoxelGrid(), EmptyGaussian(weight=10.0)
    ego = _random_gaussians(6_400, seed=11)
    received = Gaussians.cat([_random_gaussians(6_400, seed=12 + i) for i in range(2)])
    labels = torch.randint(1, 14, grid.shape, generator=torch.Generator().manual_seed(0), dtype=torch.uint8)
    torch.manual_seed(0)
    fusion = CrossAgentFusion()
    with torch.no_grad():  # non-zero heads, as after training
        for head in (fusion.mlp[-1], fusion.unmatched[-1]):
            head.weight.normal_(0.0, 0.05)
    frame = cache_fusion_frame(fusion, ego, received, grid, 3.0)

    def cached() -> None:
        fusion.zero_grad()
        occupancy_loss(fused_logits(fusion, *frame, grid=grid, empty=empty, radius_sigmas=3.0), labels).backward()

    def whole() -> None:
        fusion.zero_grad()
        occupancy_loss(splat(fusion(ego, received), grid, empty=empty, backend="torch"), labels).backward()

    for threads in thread_counts:
        torch.set_num_threads(threads)
        ms_cached, ms_whole = _median_ms(cached, repeats), _median_ms(whole, repeats)
        context = {"threads": threads, "cores": cores, "n_ego": 6_400, "n_received": 12_800,
                   "ego_with_neighbours": int(frame[2].changed.sum()), "unmatched": int((~frame[2].matched).sum())}
        print(json.dumps({"metric": "fusion_train_step_ms", "value": round(ms_cached, 1), "unit": "ms",
                          "path": "cached frame", **context}))
        print(json.dumps({"metric": "fusion_train_step_ms", "value": round(ms_whole, 1), "unit": "ms",
                          "path": "whole fused set", **context}))
        print(json.dumps({"metric": "fusion_train_step_speedup", "value": round(ms_whole / ms_cached, 2),
                          "unit": "x", **context}))


if __name__ == "__main__":
    main()
