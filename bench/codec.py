"""Benchmark of the packet codecs: bytes per Gaussian, throughput on one core, signature cost,
per-field reconstruction error and voxel agreement after splatting. Prints JSON lines.

    .venv/bin/python bench/codec.py [--n 25600] [--repeats 5] [--data scene uniform]

Data sets: ``scene``, Gaussians on the surfaces of a synthetic street (road, sidewalks, walls,
vehicles, poles, trees) with surface-aligned flat scales and confident semantics, the structure a
trained encoder produces (synthetic); ``uniform``, everything uniformly random (the incompressible
worst case); ``oracle`` and ``learned``, what the real encoders send on the default scenario
(``vogs_cp.scenarios.default_scenario()``, generated on first use): frame 0 of a non-ego CAV, its
oracle (LiDAR-fitted, at most --n Gaussians) or learned (shipped checkpoint) Gaussians moved into
the ego's frame and culled to the ego's ROI, as an agent sends them.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time

import numpy as np
import torch

from vogs_cp.protocol import (
    CODECS,
    GaussianPacket,
    KeyRegistry,
    Signer,
    Verifier,
    compact_order,
    decode,
    encode,
    generate_keypair,
)
from vogs_cp_core import NUM_CLASSES, Gaussians, VoxelGrid, logits_to_labels, random_quaternions, splat

GRID = VoxelGrid()
ROI_MIN, ROI_MAX = GRID.range_min, GRID.range_max


def emit(metric: str, value: float, unit: str, **context) -> None:
    print(
        json.dumps({"metric": metric, "value": value, "unit": unit, "cores": os.cpu_count(), **context}),
        flush=True,
    )


def _surface(
    n: int, rng: np.random.Generator, *, centre, half, normal_axis: int, label: int, yaw: float = 0.0
):
    """n Gaussians on an axis-aligned box face (half sizes, normal along normal_axis), rotated by yaw."""
    local = rng.uniform(-1, 1, (n, 3)) * np.asarray(half)
    local[:, normal_axis] = rng.normal(0, 0.02, n)
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    means = local @ rot.T + np.asarray(centre)
    scales = np.exp(rng.normal(math.log(0.3), 0.35, (n, 3)))
    scales[:, normal_axis] = np.exp(rng.normal(math.log(0.05), 0.3, n))
    tilt = rng.normal(0, 0.05, (n, 3))  # small rotations around the face's frame
    angle = np.linalg.norm(tilt, axis=1, keepdims=True)
    q_tilt = np.concatenate([np.cos(angle / 2), np.sin(angle / 2) * tilt / np.maximum(angle, 1e-9)], axis=1)
    q_yaw = np.array([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)])
    w1, v1 = q_yaw[0], q_yaw[1:]
    w2, v2 = q_tilt[:, :1], q_tilt[:, 1:]
    q = np.concatenate([w1 * w2 - v2 @ v1[:, None], w1 * v2 + w2 * v1 + np.cross(v1, v2)], axis=1)
    return means, scales, q, np.full(n, label)


def scene_gaussians(n: int, *, seed: int = 0) -> Gaussians:
    rng = np.random.default_rng(seed)
    parts = []
    share = {"road": 0.35, "sidewalk": 0.15, "wall": 0.2, "vehicle": 0.15, "pole": 0.03, "tree": 0.12}
    counts = {k: int(v * n) for k, v in share.items()}
    counts["road"] += n - sum(counts.values())
    parts.append(
        _surface(counts["road"], rng, centre=(0, 0, -1.9), half=(19.9, 7, 0), normal_axis=2, label=5)
    )
    for side in (-1, 1):
        k = counts["sidewalk"] // 2 + (counts["sidewalk"] % 2 if side > 0 else 0)
        parts.append(_surface(k, rng, centre=(0, side * 9, -1.75), half=(19.9, 2, 0), normal_axis=2, label=6))
        k = counts["wall"] // 2 + (counts["wall"] % 2 if side > 0 else 0)
        parts.append(
            _surface(k, rng, centre=(0, side * 11.5, -0.6), half=(19.9, 0, 1.4), normal_axis=1, label=1)
        )
    cars = 12
    for i in range(cars):
        k = counts["vehicle"] // cars + (counts["vehicle"] % cars if i == 0 else 0)
        centre = (rng.uniform(-17, 17), rng.choice([-4.5, -1.5, 1.5, 4.5]), -1.2)
        parts.append(_surface(k, rng, centre=centre, half=(2.2, 0.9, 0.6), normal_axis=int(rng.integers(0, 3)),
                              label=8, yaw=float(rng.normal(0, 0.1))))  # fmt: skip
    for i, x in enumerate(np.linspace(-18, 18, 8)):
        k = counts["pole"] // 8 + (counts["pole"] % 8 if i == 0 else 0)
        parts.append(_surface(k, rng, centre=(x, 10.5, -0.8), half=(0.1, 0, 1.4), normal_axis=1, label=4))
    k = counts["tree"]
    blobs = rng.uniform((-19, -10.5, -0.5), (19, 10.5, 0.5), (10, 3))
    tree_means = blobs[rng.integers(0, 10, k)] + rng.normal(0, 0.8, (k, 3))
    tree_means = np.clip(tree_means, np.asarray(ROI_MIN) + 0.01, np.asarray(ROI_MAX) - 0.01)
    tree_q = random_quaternions(k, generator=torch.Generator().manual_seed(seed)).numpy()
    parts.append((tree_means, np.exp(rng.normal(math.log(0.35), 0.3, (k, 3))), tree_q, np.full(k, 7)))
    means, scales, rotations, labels = (np.concatenate(x) for x in zip(*parts))
    means = np.clip(means, np.asarray(ROI_MIN) + 1e-3, np.asarray(ROI_MAX) - 1e-3)
    scales = np.clip(scales, 0.01, 1.8)
    rotations = rotations / np.linalg.norm(rotations, axis=1, keepdims=True)
    rotations = np.where(rotations[:, :1] < 0, -rotations, rotations)
    logits = rng.normal(0, 1.0, (len(labels), NUM_CLASSES))
    logits[np.arange(len(labels)), labels - 1] += 4.0 + rng.normal(0, 1.0, len(labels))
    logits[:, NUM_CLASSES - 1] = -np.inf  # normal Gaussians carry 0 on the empty channel
    semantics = np.exp(logits - logits.max(1, keepdims=True))
    semantics /= semantics.sum(1, keepdims=True)
    opacities = rng.beta(5, 2, len(labels))
    f = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))  # noqa: E731
    return Gaussians(f(means), f(scales), f(rotations), f(opacities), f(semantics))


def uniform_gaussians(n: int, *, seed: int = 0) -> Gaussians:
    gen = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(ROI_MIN), torch.tensor(ROI_MAX)
    means = lo + torch.rand(n, 3, generator=gen) * (hi - lo)
    scales = torch.exp(math.log(0.01) + torch.rand(n, 3, generator=gen) * math.log(180.0))
    semantics = torch.softmax(torch.randn(n, NUM_CLASSES, generator=gen) * 3, dim=1)
    return Gaussians(
        means, scales, random_quaternions(n, generator=gen), torch.rand(n, generator=gen), semantics
    )


def encoder_gaussians(encoder: str, n: int) -> Gaussians:
    """The Gaussians a non-ego CAV of the default scenario sends the ego at frame 0 (ego frame, culled)."""
    from vogs_cp.agents.runtime.models import LearnedEncoder, OracleEncoder
    from vogs_cp.scenarios import default_scenario, load_frame, open_dataset
    from vogs_cp_core import cull_to_roi, relative_transform, transform_gaussians

    scenario = open_dataset(default_scenario(progress=False)).scenarios[0]
    sender = next(c for c in scenario.cav_ids if c != scenario.ego_id)
    stamp = scenario.timestamps[0]
    if encoder == "oracle":
        enc = OracleEncoder(scenario, grid=GRID, max_gaussians=n)
        frame = load_frame(scenario, sender, stamp, images=False)
    else:
        enc = LearnedEncoder()
        frame = load_frame(scenario, sender, stamp, image_size=enc.image_size)
    ego = load_frame(scenario, scenario.ego_id, stamp, images=False)
    g = enc.encode(frame).gaussians
    moved = transform_gaussians(g, relative_transform(frame.lidar_to_world, ego.lidar_to_world))
    return cull_to_roi(moved, ROI_MIN, ROI_MAX)[0]


def data_gaussians(data: str, n: int) -> Gaussians:
    if data == "scene":
        return scene_gaussians(n, seed=0)
    if data == "uniform":
        return uniform_gaussians(n, seed=0)
    return encoder_gaussians(data, n)


def best_time(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def logits_of(g: Gaussians) -> torch.Tensor:
    """Semantic logits [X, Y, Z, 13] without the empty Gaussian: a voxel is occupied where any Gaussian reaches."""
    return splat(g, GRID, empty=None)


def field_errors(reference: Gaussians, decoded: Gaussians) -> dict[str, float]:
    unit = lambda q: q.double() / q.double().norm(dim=1, keepdim=True)  # noqa: E731
    dot = (unit(reference.rotations) * unit(decoded.rotations)).sum(1).abs().clamp(max=1.0)
    return {
        "means_m": (reference.means - decoded.means).abs().max().item(),
        "scales_rel": (decoded.scales / reference.scales - 1).abs().max().item(),
        "rotation_deg": math.degrees(2 * torch.arccos(dot).max().item()),
        "opacity": (reference.opacities - decoded.opacities).abs().max().item(),
        "semantics": (reference.semantics - decoded.semantics).abs().max().item(),
    }


def run(n: int, repeats: int, data_sets: list[str], agreement: bool) -> None:
    torch.set_num_threads(1)
    signer = Signer("641", generate_keypair()[0])
    registry = KeyRegistry({"641": signer.public_key})
    variants = [("f32", {}), ("f16", {}), ("compact", {"zstd": True}), ("compact", {"zstd": False})]
    for data in data_sets:
        g = data_gaussians(data, n)
        pkt = GaussianPacket("641", "650", 1, 1, 100_000_000, np.eye(4), ROI_MIN, ROI_MAX, g)
        reference_logits = logits_of(g) if agreement else None
        for codec, options in variants:
            ctx = {"codec": codec, "data": data, "n": len(g), **options}
            signed = encode(pkt, codec=codec, signer=signer, **options)
            emit("codec_bytes_per_gaussian", len(signed) / len(g), "B", **ctx, signed=True)
            unsigned = encode(pkt, codec=codec, **options)
            t_enc = best_time(lambda: encode(pkt, codec=codec, **options), repeats)  # noqa: B023
            t_dec = best_time(lambda: decode(unsigned), repeats)  # noqa: B023
            emit("codec_encode_gaussians_per_s", len(g) / t_enc, "1/s", **ctx, threads=1)
            emit("codec_decode_gaussians_per_s", len(g) / t_dec, "1/s", **ctx, threads=1)
            emit("codec_encode_decode_gaussians_per_s", len(g) / (t_enc + t_dec), "1/s", **ctx, threads=1)
            t_sign = best_time(lambda: signer.sign(unsigned), repeats)  # noqa: B023
            seq = iter(range(2, 10**6))
            msgs = [encode(GaussianPacket("641", "650", 1, next(seq), 100_000_000, np.eye(4), ROI_MIN, ROI_MAX, g[:0]),
                           signer=signer) for _ in range(repeats + 2)]  # fmt: skip
            t_verify = best_time(lambda: signer.public_key.verify(signed[-64:], signed[:-64]), repeats)  # noqa: B023
            emit("codec_sign_ms", t_sign * 1e3, "ms", **ctx, bytes=len(unsigned))
            emit("codec_verify_ms", t_verify * 1e3, "ms", **ctx, bytes=len(signed))
            verifier = Verifier(registry)
            t_small = best_time(
                lambda msgs=msgs, verifier=verifier: decode(msgs.pop(), verifier=verifier), repeats
            )
            emit("codec_verify_empty_packet_ms", t_small * 1e3, "ms", **ctx)
            decoded = decode(unsigned).gaussians
            reference = g
            if codec == "compact" and options.get("zstd", True):
                reference = g[torch.from_numpy(compact_order(g.means, ROI_MIN, ROI_MAX))]
            for name, value in field_errors(reference, decoded).items():
                emit(
                    "codec_field_error_max",
                    value,
                    name.rsplit("_", 1)[-1] if "_" in name else "1",
                    field=name,
                    **ctx,
                )
            if agreement:
                labels, reference_labels = (
                    logits_to_labels(logits_of(decoded)),
                    logits_to_labels(reference_logits),
                )
                occupied = reference_logits.sum(dim=-1) > 0
                agree = (labels[occupied] == reference_labels[occupied]).double().mean().item()
                emit("codec_voxel_agreement", agree, "fraction", **ctx, occupied_voxels=int(occupied.sum()))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=25_600)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--data", nargs="+", choices=("scene", "uniform", "oracle", "learned"),
                        default=["scene", "uniform", "oracle", "learned"])  # fmt: skip
    parser.add_argument("--no-agreement", action="store_true", help="skip splatting (faster)")
    args = parser.parse_args()
    assert set(CODECS) == {"f32", "f16", "compact"}
    run(args.n, args.repeats, args.data, not args.no_agreement)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
