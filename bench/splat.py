"""Splatting throughput: Gaussian-voxel pairs per second of each backend, one JSON object per line.

Seeded Gaussians on the default OPV2V grid (means uniform in the grid, scales log-uniform in
[0.08, 0.6] m, random rotations, radius_sigmas 3). Pairs are the cube pairs inside the grid
(``count_pairs``), the same unit for every backend and support, so figures compare as ratios.
The reference runs on a subsample of the Gaussians and is scaled by that subsample's own pair count.
The torch backend's forward + backward is timed twice, with its pairs found by the compiled finder
(``pair_finder: numba``, the default on the CPU) and by its own dense-cube search (``torch``), and
``torch_backward_speedup_of_compiled_pairs`` is their ratio.

``splat_learned_frame_ms`` is what an ego splats each frame in the default run: the learned
encoder's Gaussians (shipped checkpoint) of default-scenario frames, the ego's own 6,400 and its own
with the neighbours' stacked (moved into its frame, culled to its grid), numba on one thread, against
the kernel solving every column's z range (``z_scan`` 0) in the same run, round robin.
``slp_vectorized`` says whether the kernels were compiled with LLVM's SLP vectorizer (the default;
``VOGS_CP_NUMBA_SLP=0`` with a fresh ``NUMBA_CACHE_DIR`` times them without it).

    .venv/bin/python bench/splat.py [--quick] [--only learned]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import time
from collections.abc import Callable
from functools import partial

import torch

from vogs_cp.agents.launch.cputime import machine
from vogs_cp_core import Gaussians, VoxelGrid, random_quaternions
from vogs_cp_core._splat_numba import warm_up
from vogs_cp_core.splatting import count_pairs, splat

RADIUS_SIGMAS = 3.0
MACHINE = machine()  # CPU model, vector extension, cores: in every row


def seeded_gaussians(n: int, grid: VoxelGrid, *, seed: int = 0) -> Gaussians:
    gen = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(grid.range_min), torch.tensor(grid.range_max)
    means = lo + torch.rand(n, 3, generator=gen) * (hi - lo)
    scales = torch.exp(torch.empty(n, 3).uniform_(math.log(0.08), math.log(0.6), generator=gen))
    semantics = torch.softmax(torch.randn(n, 13, generator=gen), dim=-1)
    return Gaussians(
        means, scales, random_quaternions(n, generator=gen), torch.rand(n, generator=gen), semantics
    )


def median_seconds(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time of fn over repeats calls, after one untimed call (JIT, caches, allocator)."""
    fn()
    times = []
    for _ in range(repeats):
        tic = time.perf_counter()
        fn()
        times.append(time.perf_counter() - tic)
    return statistics.median(times)


def forward_and_backward(g: Gaussians, grid: VoxelGrid, backend: str, *, pair_finder: str = "auto") -> None:
    leaves = [t.detach().clone().requires_grad_(True) for t in g.as_tuple()]
    out = splat(Gaussians(*leaves), grid, radius_sigmas=RADIUS_SIGMAS, backend=backend, pair_finder=pair_finder)
    out.sum().backward()


def emit(metric: str, pairs: int, seconds: float, **context) -> None:
    row = {"metric": metric, "value": round(pairs / seconds), "unit": "pairs/s", **context}
    row.update(seconds=round(seconds, 6), pairs=pairs, **MACHINE)
    print(json.dumps(row), flush=True)


def bench_learned_frames(*, n_timestamps: int, repeats: int) -> None:
    import model as model_bench  # bench/model.py, beside this script: the shipped encoder on default frames

    from vogs_cp_core._splat_numba import Z_SCAN, accumulate_lanes, slp_enabled

    encoder, source = model_bench.shipped_encoder()
    sets: dict[str, list[Gaussians]] = {"own": [], "own+received": []}
    for frame in model_bench.default_frames(n_timestamps, encoder.cfg.image_size):
        own, received = model_bench.fusion_inputs_of(encoder, frame)
        sets["own"].append(own)
        sets["own+received"].append(Gaussians.cat([own, received]))
    grid, before = VoxelGrid(), torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for label, gaussians in sets.items():
            times: dict[int, list[float]] = {Z_SCAN: [], 0: []}
            for _ in range(repeats):
                for g in gaussians:
                    for z_scan, samples in times.items():
                        tic = time.perf_counter()
                        accumulate_lanes(g, grid, radius_sigmas=RADIUS_SIGMAS, mode="additive", support="ellipsoid",
                                         z_scan=z_scan)
                        samples.append(time.perf_counter() - tic)
            ms, baseline_ms = (statistics.median(times[z]) * 1e3 for z in (Z_SCAN, 0))
            print(json.dumps({
                "metric": "splat_learned_frame_ms", "value": round(ms, 2), "unit": "ms", "set": label,
                "n_gaussians": round(statistics.median(len(g) for g in gaussians)), "frames": len(gaussians),
                "repeats": repeats, "threads": 1, "encoder": "learned", "checkpoint": source,
                "data": "default scenario", "backend": "numba", "support": "ellipsoid", "z_scan": Z_SCAN,
                "baseline_ms_solving_every_column": round(baseline_ms, 2), "slp_vectorized": slp_enabled(),
                "speedup": round(baseline_ms / ms, 3), **MACHINE,
            }), flush=True)
    finally:
        torch.set_num_threads(before)


def main(*, quick: bool, only: str | None = None) -> None:
    from vogs_cp.agents.runtime.heap import retain_freed_memory

    retain_freed_memory()  # as every agent process does (agents/runtime/heap.py)
    warm_up()  # the JIT compiles (or loads its cache) here, outside every measurement
    bench_learned_frames(n_timestamps=2 if quick else 5, repeats=1 if quick else 5)
    if only == "learned":
        return
    grid = VoxelGrid()
    fast_repeats, slow_repeats = (1, 1) if quick else (7, 3)
    subsample = 16 if quick else 64
    for n in (6_400, 25_600):
        g = seeded_gaussians(n, grid)
        sub = g[:subsample]
        pairs, sub_pairs = count_pairs(g, grid, RADIUS_SIGMAS), count_pairs(sub, grid, RADIUS_SIGMAS)
        inside = round(count_pairs(g, grid, RADIUS_SIGMAS, support="ellipsoid") / pairs, 4)
        for threads in sorted({1, os.cpu_count() or 1}):
            torch.set_num_threads(threads)
            context = dict(n=n, threads=threads, inside_fraction=inside)
            for support in ("cube", "ellipsoid"):
                run = partial(splat, g, grid, radius_sigmas=RADIUS_SIGMAS, backend="numba", support=support)
                seconds = median_seconds(run, fast_repeats)
                emit("splat_forward_pairs_per_s", pairs, seconds, **context, backend="numba", support=support)
            context["support"] = "ellipsoid"
            run = partial(splat, g, grid, radius_sigmas=RADIUS_SIGMAS, backend="torch")
            emit(
                "splat_forward_pairs_per_s",
                pairs,
                median_seconds(run, slow_repeats),
                **context,
                backend="torch",
            )
            run = partial(splat, sub, grid, radius_sigmas=RADIUS_SIGMAS, backend="reference")
            seconds = median_seconds(run, slow_repeats)
            emit(
                "splat_forward_pairs_per_s",
                sub_pairs,
                seconds,
                **context,
                backend="reference",
                subsample=subsample,
            )
            seconds = median_seconds(partial(forward_and_backward, g, grid, "torch"), slow_repeats)
            emit("splat_backward_pairs_per_s", pairs, seconds, **context, backend="torch", pair_finder="numba")
            # the torch backend's own dense-cube pair search
            dense = median_seconds(partial(forward_and_backward, g, grid, "torch", pair_finder="dense"), slow_repeats)
            emit("splat_backward_pairs_per_s", pairs, dense, **context, backend="torch", pair_finder="torch")
            print(json.dumps({"metric": "torch_backward_speedup_of_compiled_pairs", "value": round(dense / seconds, 2),
                              "unit": "x", **context, **MACHINE}), flush=True)
            seconds = median_seconds(partial(forward_and_backward, sub, grid, "reference"), slow_repeats)
            emit(
                "splat_backward_pairs_per_s",
                sub_pairs,
                seconds,
                **context,
                backend="reference",
                subsample=subsample,
            )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--quick", action="store_true", help="one repeat each and a smaller reference subsample"
    )
    parser.add_argument("--only", choices=("learned",), help="only the learned encoder's frames")
    args = parser.parse_args()
    main(quick=args.quick, only=args.only)
