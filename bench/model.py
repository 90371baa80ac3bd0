"""Benchmarks of the learned model on real default-scenario frames: encoder forward per CAV frame and
cross-agent fusion forward per ego frame, eager torch against each compiled inference path, and one fusion
training step (loss forward + backward) through the learned stage's cached frame against splatting the
whole fused set.

Candidates run round-robin (every repeat times every frame with every candidate, in turn), so the
machine's load falls on all of them alike; each line gives its median over all (repeat, frame) samples,
its ratio to eager torch measured in the same run and its largest output error against eager over all
frames. Fusion inputs are formed as agents/agent.py ``_send`` forms them: every CAV's frame encoded by the
shipped encoder, the neighbours' Gaussians moved into the ego frame and culled to its ROI.

Prints one JSON object per line: {"metric", "value", "unit", ...context}. Figures depend on the load of
the machine (``load_avg_1m`` is in every line); compare them as ratios within one run. ``value`` is wall
time; ``cpu_ms`` is the process CPU time of the same calls, which on a shared machine leaves out the time
spent waiting for a core (still not the cache contention).

    python bench/model.py [--repeats 5] [--frames 3] [--quick] [--variants] [--no-train-step] [--compare-ckpt PATH]
                          [--glibc-heap]

Like every agent process, the bench first keeps freed blocks in the heap (``heap: retained`` in every
line; agents/runtime/heap.py); ``--glibc-heap`` leaves glibc's malloc as it is. ``--heap-rounds N`` only
times what that buys: the compiled encoder alone in fresh processes, the two heaps alternating.

--quick: one timestamp, 2 repeats, no random-set fusion, no training step. --variants: the forward time
of untrained variants of the shipped encoder's configuration (one block, a narrower embedding or feature
map, no learned keypoints, fewer Gaussians; ``VARIANTS``), to estimate what a model change would buy. --compare-ckpt PATH
(repeatable): the compiled forward of each of those checkpoints' encoders round-robin with the shipped
one's, on the same frames (``ratio_to_shipped``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import time
from collections import defaultdict
from collections.abc import Callable

import numpy as np
import torch
from torch import nn

from vogs_cp.agents.launch.cputime import machine
from vogs_cp.agents.runtime.heap import retain_freed_memory
from vogs_cp_core import (
    Gaussians,
    VoxelGrid,
    cull_to_roi,
    random_quaternions,
    relative_transform,
    transform_gaussians,
)
from vogs_cp_core.encoder import EncoderConfig, GaussianEncoder
from vogs_cp_core.fusion import CrossAgentFusion

FIELDS = ("means", "scales", "rotations", "opacities", "semantics")
ERROR_KEYS = ("max_abs_err_means_m", "max_abs_err_scales_m", "max_abs_err_rotations", "max_abs_err_opacities",
              "max_abs_err_semantics")
ENCODER_PATHS = {"eager": "torch", "numba": "numba"}  # bench name -> GaussianEncoder.forward backend
FUSION_PATHS = {"eager": "torch", "numba": "numba"}  # bench name -> CrossAgentFusion.fuse (search) backend
MACHINE = machine()  # CPU model, vector extension, cores: in every row
HEAP = {"mode": "glibc"}  # "retained" once main raised glibc's thresholds as the agents do


def _emit(metric: str, value: float, unit: str, **context) -> None:
    row = {"metric": metric, "value": round(value, 2), "unit": unit, **context}
    row.update(**MACHINE, load_avg_1m=round(os.getloadavg()[0], 2))
    row.setdefault("heap", HEAP["mode"])
    print(json.dumps(row), flush=True)


def _round_robin(candidates: dict[str, Callable[[object], object]], inputs: list, repeats: int,
                 cpu: dict[str, float] | None = None) -> dict[str, float]:
    """Median wall ms per call of every candidate over repeats x inputs, candidates interleaved; one
    untimed call of each first (JIT, caches, allocator). cpu, if given, receives the median process CPU
    ms per call (all threads): on a loaded machine it leaves out the time spent waiting for a core."""
    for fn in candidates.values():
        fn(inputs[0])
    times, cpu_times = defaultdict(list), defaultdict(list)
    for _ in range(repeats):
        for x in inputs:
            for name, fn in candidates.items():
                tic, cpu_tic = time.perf_counter(), time.process_time()
                fn(x)
                times[name].append((time.perf_counter() - tic) * 1e3)
                cpu_times[name].append((time.process_time() - cpu_tic) * 1e3)
    if cpu is not None:
        cpu.update({name: statistics.median(t) for name, t in cpu_times.items()})
    return {name: statistics.median(t) for name, t in times.items()}


def _max_errors(pairs: list[tuple[Gaussians, Gaussians]]) -> dict[str, float]:
    """Largest |a - b| per field over all (candidate, eager) pairs of sets."""
    out = dict.fromkeys(ERROR_KEYS, 0.0)
    for a, b in pairs:
        if len(a) != len(b):
            return dict.fromkeys(ERROR_KEYS, math.inf)
        for key, x, y in zip(ERROR_KEYS, a.as_tuple(), b.as_tuple()):
            out[key] = max(out[key], float((x - y).abs().max()) if x.numel() else 0.0)
    return {k: float(f"{v:.3g}") for k, v in out.items()}


# --------------------------------------------------------------------------- real frames


def shipped_encoder() -> tuple[GaussianEncoder, str]:
    from vogs_cp.agents.checkpoints import load_encoder, shipped_checkpoint

    if shipped_checkpoint() is not None:
        return load_encoder(), "shipped"
    return GaussianEncoder(EncoderConfig()).eval(), "default-config-untrained"


def _fusion() -> tuple[CrossAgentFusion, str]:
    from vogs_cp.agents.checkpoints import CheckpointError, load_fusion

    try:
        return load_fusion(), "shipped"
    except (CheckpointError, FileNotFoundError):
        return CrossAgentFusion().eval(), "untrained"


def default_frames(n_timestamps: int, image_size: tuple[int, int]) -> list[dict]:
    """Per timestamp of the default scenario: {cav: (images [1, 4, 3, H, W], lidar_to_image [1, 4, 4, 4],
    lidar_to_world [4, 4])}, plus the ego's id under "ego"; the timestamps spread over the drive."""
    from vogs_cp.scenarios import default_scenario, load_frame, open_dataset

    scenario = open_dataset(default_scenario(progress=False)).scenarios[0]
    stamps = scenario.timestamps
    picks = sorted({stamps[round(i * (len(stamps) - 1) / max(1, n_timestamps - 1))] for i in range(n_timestamps)})
    out = []
    for ts in picks:
        per_cav = {"ego": scenario.ego_id}
        for cav in scenario.cav_ids:
            frame = load_frame(scenario, cav, ts, image_size=image_size)
            images = torch.from_numpy(np.stack([c.image for c in frame.cameras])).permute(0, 3, 1, 2).float()
            l2i = torch.stack([torch.as_tensor(c.lidar_to_image, dtype=torch.float32) for c in frame.cameras])
            per_cav[cav] = (images.div(255.0)[None], l2i[None], frame.lidar_to_world)
        out.append(per_cav)
    return out


def fusion_inputs_of(model: GaussianEncoder, frame: dict) -> tuple[Gaussians, Gaussians]:
    """(the ego's own Gaussians, the neighbours' moved into its frame, culled to its ROI, stacked)."""
    grid, ego = VoxelGrid(), frame["ego"]
    with torch.no_grad():
        sets = {cav: (model(v[0], v[1])[0], v[2]) for cav, v in frame.items() if cav != "ego"}
    received = []
    for cav, (g, pose) in sets.items():
        if cav != ego:
            moved = transform_gaussians(g, relative_transform(pose, sets[ego][1]))
            received.append(cull_to_roi(moved, grid.range_min, grid.range_max)[0])
    return sets[ego][0], Gaussians.cat(received)


def bench_encoder(model: GaussianEncoder, source: str, frames: list[dict], threads: int, repeats: int) -> None:
    inputs = [v[:2] for f in frames for cav, v in f.items() if cav != "ego"]
    candidates = {
        name: (lambda x, b=backend: model(*x, backend=b)) for name, backend in ENCODER_PATHS.items()
    }
    with torch.no_grad():
        cpu: dict[str, float] = {}
        ms = _round_robin(candidates, inputs, repeats, cpu)
        outputs = {name: [model(*x, backend=b)[0] for x in inputs] for name, b in ENCODER_PATHS.items()}
    w, h = model.cfg.image_size
    for name in ENCODER_PATHS:
        _emit("encoder_forward_ms", ms[name], "ms", path=name, threads=threads,
              speedup_vs_eager=round(ms["eager"] / ms[name], 2), cpu_ms=round(cpu[name], 2),
              cpu_speedup_vs_eager=round(cpu["eager"] / cpu[name], 2),
              **_max_errors(list(zip(outputs[name], outputs["eager"]))), n_frames=len(inputs), repeats=repeats,
              n_gaussians=model.cfg.num_gaussians, cameras=model.cfg.num_cameras, image_size=f"{w}x{h}",
              blocks=model.cfg.num_blocks, weights=source)


def bench_encoder_stages(model: GaussianEncoder, frames: list[dict], threads: int, repeats: int) -> None:
    """Where the numba path's time goes: forward hooks on the backbone and each block's layers, the
    compiled sampling timed around the block's sample_compiled and the compiled residual layer norms
    around _encoder_numba.add_layer_norm; "rest" is the elementwise torch work and the two products the
    compiled update runs without their modules (out_proj, the FFN's second layer). The first block's
    layers before its sampling are computed once per parameter version."""
    import vogs_cp_core._encoder_numba as kernels

    totals: dict[str, float] = defaultdict(float)
    stack: list[float] = []
    stage_of = {model.backbone: "backbone + FPN"}
    for block in model.blocks:
        stage_of.update({block.param_embed: "param_embed MLP", block.learned_offsets: "offset + weight linears",
                         block.sample_weights: "offset + weight linears", block.ffn[0]: "FFN first layer",
                         block.head: "head MLP"})
    handles = []
    for module, stage in stage_of.items():
        handles.append(module.register_forward_pre_hook(lambda *_: stack.append(time.perf_counter())))
        handles.append(module.register_forward_hook(
            lambda *_, s=stage: totals.__setitem__(s, totals[s] + time.perf_counter() - stack.pop())))

    def timed(fn: Callable, stage: str) -> Callable:
        def wrapped(*args, **kwargs):
            tic = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                totals[stage] += time.perf_counter() - tic
        return wrapped

    for block in model.blocks:
        block.sample_compiled = timed(block.sample_compiled, "sampling kernel")
    add_layer_norm = kernels.add_layer_norm
    kernels.add_layer_norm = timed(add_layer_norm, "residual + layer norm kernel")
    inputs = [v[:2] for f in frames for cav, v in f.items() if cav != "ego"]
    try:
        with torch.no_grad():
            model(*inputs[0], backend="numba")
            totals.clear()
            tic = time.perf_counter()
            for _ in range(repeats):
                for x in inputs:
                    model(*x, backend="numba")
            whole = time.perf_counter() - tic
    finally:
        for h in handles:
            h.remove()
        for block in model.blocks:
            del block.sample_compiled
        kernels.add_layer_norm = add_layer_norm
    n = repeats * len(inputs)
    totals["rest (state updates, out_proj and FFN output products, packing)"] = whole - sum(totals.values())
    for stage, seconds in sorted(totals.items(), key=lambda kv: -kv[1]):
        _emit("encoder_stage_ms", seconds / n * 1e3, "ms", stage=stage, path="numba", threads=threads,
              share=round(seconds / whole, 3))


def bench_fusion(fusion: CrossAgentFusion, source: str, inputs: list[tuple[Gaussians, Gaussians]], threads: int,
                 repeats: int, *, label: str) -> None:
    candidates = {name: (lambda x, b=backend: fusion.fuse(*x, backend=b)) for name, backend in FUSION_PATHS.items()}
    with torch.no_grad():
        cpu: dict[str, float] = {}
        ms = _round_robin(candidates, inputs, repeats, cpu)
        outs = {name: [fusion.fuse(*x, backend=b) for x in inputs] for name, b in FUSION_PATHS.items()}
        plan_ms = _round_robin({name: (lambda x, b=backend: fusion.plan(*x, backend=b))
                                for name, backend in FUSION_PATHS.items()}, inputs, repeats)
    eager = outs["eager"]
    for name in FUSION_PATHS:
        same = all(torch.equal(a.neighbours, b.neighbours) for a, b in zip(outs[name], eager))
        _emit("fusion_forward_ms", ms[name], "ms", path=name, threads=threads, inputs=label,
              speedup_vs_eager=round(ms["eager"] / ms[name], 2), cpu_ms=round(cpu[name], 2),
              cpu_speedup_vs_eager=round(cpu["eager"] / cpu[name], 2), plan_ms=round(plan_ms[name], 2),
              same_neighbours=same, **_max_errors([(a.gaussians, b.gaussians) for a, b in zip(outs[name], eager)]),
              n_frames=len(inputs), repeats=repeats, n_ego=round(statistics.mean(len(e) for e, _ in inputs)),
              n_received=round(statistics.mean(len(r) for _, r in inputs)),
              ego_with_neighbours=round(statistics.mean(int(o.changed.sum()) for o in eager)),
              radius_m=fusion.radius, max_neighbors=fusion.max_neighbors, weights=source)


# --------------------------------------------------------------------------- synthetic sets and variants


def _random_gaussians(n: int, *, seed: int) -> Gaussians:
    gen = torch.Generator().manual_seed(seed)
    means = torch.rand(n, 3, generator=gen) * torch.tensor([40.0, 40.0, 3.2]) + torch.tensor([-20.0, -20.0, -2.3])
    sem = torch.rand(n, 13, generator=gen) * 10
    sem[:, 12] = 0
    return Gaussians(means, torch.rand(n, 3, generator=gen) * 0.5 + 0.05, random_quaternions(n, generator=gen),
                     torch.rand(n, generator=gen), sem)


# What a smaller model would buy, each a change of the shipped encoder's configuration (EncoderConfig fields).
VARIANTS: dict[str, dict] = {
    "shipped config": {},
    "1 block": {"num_blocks": 1},
    "embed 48": {"embed_dim": 48},
    "feature 16": {"feature_dim": 16},
    "no learned keypoints": {"num_learned_points": 0},
    "4,800 Gaussians": {"num_gaussians": 4800},
    "1 block + embed 48": {"num_blocks": 1, "embed_dim": 48},
    "embed 48 + feature 16": {"embed_dim": 48, "feature_dim": 16},
}


def _variant(shipped: EncoderConfig, overrides: dict) -> GaussianEncoder:
    """An untrained encoder of the shipped configuration with ``overrides``."""
    return GaussianEncoder(EncoderConfig.from_dict({**shipped.to_dict(), **overrides})).eval()


def bench_variants(shipped: EncoderConfig, frames: list[dict], threads: int, repeats: int) -> None:
    """Untrained variants of the shipped configuration, forward time on the numba path (round-robin);
    only the time means anything."""
    models = {name: _variant(shipped, overrides) for name, overrides in VARIANTS.items()}
    for model in models.values():
        model.warm_up()
    inputs = [v[:2] for f in frames for cav, v in f.items() if cav != "ego"]
    with torch.no_grad():
        cpu: dict[str, float] = {}
        ms = _round_robin({n: (lambda x, m=m: m(*x, backend="numba")) for n, m in models.items()}, inputs, repeats,
                          cpu)
    base = ms["shipped config"]
    for name, model in models.items():
        flops = _encoder_gflop(model)
        _emit("encoder_forward_ms", ms[name], "ms", path="numba", threads=threads, variant=name,
              overrides=VARIANTS[name], weights="untrained", ratio_to_shipped_config=round(ms[name] / base, 3),
              cpu_ms=round(cpu[name], 2), cpu_ratio_to_shipped_config=round(cpu[name] / cpu["shipped config"], 3),
              gflop_per_frame=round(flops, 3), n_frames=len(inputs), repeats=repeats)


def bench_checkpoints(shipped: GaussianEncoder, paths: list[str], frames: list[dict], threads: int,
                      repeats: int) -> None:
    """The compiled forward of other checkpoints' encoders round-robin with the shipped one's."""
    from vogs_cp.agents.checkpoints import load_encoder

    models = {"shipped": shipped, **{path: load_encoder(path).eval() for path in paths}}
    for model in models.values():
        model.warm_up()
    inputs = [v[:2] for f in frames for cav, v in f.items() if cav != "ego"]
    with torch.no_grad():
        cpu: dict[str, float] = {}
        ms = _round_robin({n: (lambda x, m=m: m(*x, backend="numba")) for n, m in models.items()}, inputs, repeats,
                          cpu)
    for name, model in models.items():
        cfg = model.cfg
        _emit("encoder_forward_ms", ms[name], "ms", path="numba", threads=threads, weights=name,
              ratio_to_shipped=round(ms[name] / ms["shipped"], 3), cpu_ms=round(cpu[name], 2),
              blocks=cfg.num_blocks, embed_dim=cfg.embed_dim, ffn_ratio=cfg.ffn_ratio,
              depthwise_backbone=cfg.depthwise_backbone, gflop_per_frame=round(_encoder_gflop(model), 3),
              n_frames=len(inputs), repeats=repeats)


def _encoder_gflop(model: GaussianEncoder) -> float:
    """Multiply-adds x 2 of the backbone's convolutions (at the trained image size, 4 cameras) and of the
    blocks' linear layers; the sampling is not counted."""
    w, h = model.cfg.image_size
    flops = 0.0

    def conv_hook(module, inputs, output):
        nonlocal flops
        k = module.kernel_size[0] * module.kernel_size[1] * module.in_channels // module.groups
        flops += 2.0 * output.numel() * k

    handles = [m.register_forward_hook(conv_hook) for m in model.backbone.modules() if isinstance(m, nn.Conv2d)]
    with torch.no_grad():
        model.backbone(torch.zeros(model.cfg.num_cameras, 3, h, w))
    for h_ in handles:
        h_.remove()
    p = model.cfg.num_gaussians
    for block in model.blocks:
        flops += sum(2.0 * p * m.in_features * m.out_features for m in block.modules() if isinstance(m, nn.Linear))
    return flops / 1e9


# --------------------------------------------------------------------------- training step (unchanged)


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
        ms = _round_robin({"cached": lambda _: cached(), "whole": lambda _: whole()}, [None], repeats)
        context = {"threads": threads, "n_ego": 6_400, "n_received": 12_800,
                   "ego_with_neighbours": int(frame[2].changed.sum()), "unmatched": int((~frame[2].matched).sum())}
        _emit("fusion_train_step_ms", ms["cached"], "ms", path="cached frame", **context)
        _emit("fusion_train_step_ms", ms["whole"], "ms", path="whole fused set", **context)
        _emit("fusion_train_step_speedup", ms["whole"] / ms["cached"], "x", **context)


def _heap_child(calls: int, n_timestamps: int) -> None:
    """One process's compiled encoder, alone (as in a vehicle): the median ms of ``calls`` forwards on
    one thread, printed as a bare number."""
    torch.set_num_threads(1)
    model, _ = shipped_encoder()
    inputs = [v[:2] for f in default_frames(n_timestamps, model.cfg.image_size) for cav, v in f.items() if cav != "ego"]
    model.warm_up()
    with torch.no_grad():
        model(*inputs[0])
        samples = []
        for i in range(calls):
            tic = time.perf_counter()
            model(*inputs[i % len(inputs)])
            samples.append((time.perf_counter() - tic) * 1e3)
    print(statistics.median(samples))


def bench_heap(rounds: int, n_timestamps: int) -> None:
    """encoder_forward_ms_by_heap: the compiled encoder alone in fresh processes, glibc's malloc as it is
    against the thresholds the agents raise (agents/runtime/heap.py), alternating for ``rounds`` rounds.
    In one process the eager path's allocations would have adapted glibc's thresholds already, which a
    vehicle never runs; so this comparison takes one process per sample instead."""
    import subprocess
    import sys

    ms: dict[str, list[float]] = {"retained": [], "glibc": []}
    for _ in range(rounds):
        for mode in ms:
            argv = [sys.executable, __file__, "--heap-child", str(n_timestamps)]
            argv += ["--glibc-heap"] if mode == "glibc" else []
            out = subprocess.run(argv, capture_output=True, text=True, check=True, timeout=600)
            ms[mode].append(float(out.stdout.strip().splitlines()[-1]))
    retained, glibc = statistics.median(ms["retained"]), statistics.median(ms["glibc"])
    _emit("encoder_forward_ms_by_heap", retained, "ms", path="numba", threads=1, heap="retained",
          glibc_heap_ms=round(glibc, 2), speedup_vs_glibc_heap=round(glibc / retained, 3), rounds=rounds,
          samples={k: [round(v, 1) for v in vs] for k, vs in ms.items()}, weights=shipped_encoder()[1])


def main(*, repeats: int, n_timestamps: int, quick: bool, variants: bool, train_step: bool,
         compare: list[str] = (), retain_heap: bool = True) -> None:
    cores = os.cpu_count() or 1
    thread_counts = sorted({1, min(2, cores), cores})
    if retain_heap and retain_freed_memory():  # as every agent process does (agents/runtime/heap.py)
        HEAP["mode"] = "retained"
    model, source = shipped_encoder()
    fusion, fusion_source = _fusion()
    frames = default_frames(n_timestamps, model.cfg.image_size)
    model.warm_up()
    fusion.warm_up()
    fusion_inputs = [fusion_inputs_of(model, f) for f in frames]
    for threads in thread_counts:
        torch.set_num_threads(threads)
        model.warm_up()  # the parallel kernel for threads > 1
        bench_encoder(model, source, frames, threads, repeats)
        bench_encoder_stages(model, frames, threads, max(1, repeats // 2))
        bench_fusion(fusion, fusion_source, fusion_inputs, threads, repeats, label="default-scenario")
        if not quick:
            random_inputs = [(_random_gaussians(25_600, seed=1),
                              Gaussians.cat([_random_gaussians(12_000, seed=2 + i) for i in range(3)]))]
            bench_fusion(fusion, fusion_source, random_inputs, threads, repeats, label="random 25,600 + 36,000")
        if variants:
            bench_variants(model.cfg, frames, threads, repeats)
        if compare:
            bench_checkpoints(model, list(compare), frames, threads, repeats)
    if train_step and not quick:
        _fusion_train_step(thread_counts, cores, repeats)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--frames", type=int, default=3, help="timestamps of the default scenario (3 CAVs each)")
    parser.add_argument("--quick", action="store_true", help="one timestamp, 2 repeats, no random sets or training step")
    parser.add_argument("--variants", action="store_true", help="also time untrained encoder variants")
    parser.add_argument("--no-train-step", dest="train_step", action="store_false")
    parser.add_argument("--compare-ckpt", dest="compare", action="append", default=[], metavar="PATH",
                        help="also time this checkpoint's encoder against the shipped one (repeatable)")
    parser.add_argument("--glibc-heap", dest="retain_heap", action="store_false",
                        help="leave glibc's malloc thresholds as they are (agents raise them: agents/runtime/heap.py)")
    parser.add_argument("--heap-rounds", type=int, default=0, metavar="N",
                        help="only time the compiled encoder in fresh processes, glibc's heap against the "
                             "agents' (encoder_forward_ms_by_heap), N alternating rounds")
    parser.add_argument("--heap-child", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.heap_child is not None:
        if args.retain_heap:
            retain_freed_memory()
        _heap_child(40, args.heap_child)
        raise SystemExit(0)
    if args.heap_rounds:
        bench_heap(args.heap_rounds, args.frames)
        raise SystemExit(0)
    if args.quick:
        args.repeats, args.frames = min(args.repeats, 2), 1
    main(repeats=args.repeats, n_timestamps=args.frames, quick=args.quick, variants=args.variants,
         train_step=args.train_step, compare=args.compare, retain_heap=args.retain_heap)
