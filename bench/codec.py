"""Benchmark of the packet codecs: bytes per Gaussian, throughput on one core, signature cost,
per-field reconstruction error, what each compact field costs, and voxel agreement after
splatting; then the cost of budgeted selection per policy. Prints JSON lines; every time is the
median of ``--repeats`` runs after one warm-up (``statistic`` and ``repeats`` in each line).

    .venv/bin/python bench/codec.py [--n 25600] [--repeats 7] [--data scene uniform]

Agreement of the decoded set with the sent one, after splatting both:

- ``codec_occupancy_agreement``: as the ego decides, over the whole grid: splatted with the empty
  Gaussian at the encoder's empty weight and the radius it was trained with, the fraction of voxels
  with the same label (empty or the same class). Most of the grid is empty in both, so beside it
  ``codec_label_agreement_occupied_either`` counts only the voxels the ego decides occupied from
  either set.
- ``codec_class_agreement_occupied``: without the empty Gaussian, the argmax over the voxels any
  sent Gaussian reaches (the figure this benchmark called codec_voxel_agreement before).

Data sets: ``scene``, Gaussians on the surfaces of a synthetic street (road, sidewalks, walls,
vehicles, poles, trees) with surface-aligned flat scales and confident semantics, the structure a
trained encoder produces (synthetic); ``uniform``, everything uniformly random (the incompressible
worst case); ``oracle`` and ``learned``, what the real encoders send on the default scenario
(``vogs_cp.scenarios.default_scenario()``, generated on first use): frame 0 of a non-ego CAV, its
oracle (LiDAR-fitted, at most --n Gaussians) or learned (shipped checkpoint) Gaussians moved into
the ego's frame and culled to the ego's ROI, as an agent sends them. The ego decides those with
the encoder's own empty weight and splat radius (the oracle's by cell size, the checkpoint's);
``scene`` and ``uniform`` have no encoder and stand in with SYNTHETIC_DECISION, the oracle's
weight for 0.4 m cells.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import time
from dataclasses import dataclass

import numpy as np
import torch

from vogs_cp.protocol import (
    CODECS,
    GaussianPacket,
    KeyRegistry,
    Signer,
    Verifier,
    compact_field_bits,
    compact_order,
    decode,
    encode,
    generate_keypair,
    select_for_budget,
)
from vogs_cp.protocol.names import PRECISIONS
from vogs_cp.protocol.visibility import camera_view
from vogs_cp_core import (
    NUM_CLASSES,
    EmptyGaussian,
    Gaussians,
    VoxelGrid,
    logits_to_labels,
    random_quaternions,
    splat,
    splat_labels,
)

GRID = VoxelGrid()
ROI_MIN, ROI_MAX = GRID.range_min, GRID.range_max
EMPTY = 13  # the empty label


@dataclass(frozen=True)
class Decision:
    """How the ego turns a splat into labels: the empty Gaussian's weight and the splat radius."""

    empty_weight: float
    radius_sigmas: float = 3.0


SYNTHETIC_DECISION = Decision(empty_weight=0.4)


@dataclass(frozen=True)
class DataSet:
    gaussians: Gaussians
    decision: Decision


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


def encoder_frames(encoder: str, n: int | None = None):
    """The encoded frame a non-ego CAV of the default scenario sends the ego at frame 0, the
    transform into the ego's frame, and the ego's cameras."""
    from vogs_cp.agents.runtime.models import LearnedEncoder, OracleEncoder
    from vogs_cp.scenarios import default_scenario, load_frame, open_dataset
    from vogs_cp_core import relative_transform

    scenario = open_dataset(default_scenario(progress=False)).scenarios[0]
    sender = next(c for c in scenario.cav_ids if c != scenario.ego_id)
    stamp = scenario.timestamps[0]
    if encoder == "oracle":
        enc = OracleEncoder(scenario, grid=GRID, max_gaussians=n)  # the learned encoder makes its own count
        frame = load_frame(scenario, sender, stamp, images=False)
    else:
        enc = LearnedEncoder()
        frame = load_frame(scenario, sender, stamp, image_size=enc.image_size)
    ego = load_frame(scenario, scenario.ego_id, stamp, images=False)
    return enc.encode(frame), relative_transform(frame.lidar_to_world, ego.lidar_to_world), ego.cameras


def encoder_data(encoder: str, n: int) -> DataSet:
    """The Gaussians a non-ego CAV of the default scenario sends the ego at frame 0 (ego frame, culled)."""
    from vogs_cp_core import cull_to_roi, transform_gaussians

    encoded, to_ego, _ = encoder_frames(encoder, n)
    moved = transform_gaussians(encoded.gaussians, to_ego)
    return DataSet(cull_to_roi(moved, ROI_MIN, ROI_MAX)[0], Decision(encoded.empty_weight, encoded.radius_sigmas))


def data_set(data: str, n: int) -> DataSet:
    if data == "scene":
        return DataSet(scene_gaussians(n, seed=0), SYNTHETIC_DECISION)
    if data == "uniform":
        return DataSet(uniform_gaussians(n, seed=0), SYNTHETIC_DECISION)
    return encoder_data(data, n)


def median_time(fn, repeats: int) -> float:
    """The median wall time of fn over ``repeats`` calls, after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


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


def ego_labels(g: Gaussians, decision: Decision) -> torch.Tensor:
    """uint8 [X, Y, Z]: the labels the ego decides from g alone."""
    empty = EmptyGaussian(weight=decision.empty_weight)
    return splat_labels(g, GRID, radius_sigmas=decision.radius_sigmas, empty=empty)[0]


@dataclass(frozen=True)
class Reference:
    """What the sent set splats to, computed once per data set."""

    logits: torch.Tensor  # [X, Y, Z, 13] without the empty Gaussian
    labels: torch.Tensor  # [X, Y, Z] as the ego decides

    @staticmethod
    def of(g: Gaussians, decision: Decision) -> Reference:
        return Reference(logits_of(g), ego_labels(g, decision))


def emit_agreement(reference: Reference, decoded: Gaussians, decision: Decision, **ctx) -> None:
    labels, reference_labels = logits_to_labels(logits_of(decoded)), logits_to_labels(reference.logits)
    reached = reference.logits.sum(dim=-1) > 0
    agree = (labels[reached] == reference_labels[reached]).double().mean().item()
    emit("codec_class_agreement_occupied", agree, "fraction", **ctx, occupied_voxels=int(reached.sum()))
    sent, got = reference.labels, ego_labels(decoded, decision)
    same = sent == got
    either = (sent != EMPTY) | (got != EMPTY)
    decided = dict(empty_weight=decision.empty_weight, radius_sigmas=decision.radius_sigmas)
    emit("codec_occupancy_agreement", same.double().mean().item(), "fraction", **ctx, **decided,
         voxels=same.numel(), occupied_voxels=int((sent != EMPTY).sum()),
         occupied_or_empty_agreement=((sent == EMPTY) == (got == EMPTY)).double().mean().item())  # fmt: skip
    emit("codec_label_agreement_occupied_either", same[either].double().mean().item(), "fraction", **ctx, **decided,
         voxels=int(either.sum()))  # fmt: skip


def run(n: int, repeats: int, data_sets: list[str], agreement: bool) -> None:
    torch.set_num_threads(1)
    signer = Signer("641", generate_keypair()[0])
    registry = KeyRegistry({"641": signer.public_key})
    # compact's precision presets (vogs-cp run --precision): full (the codec's defaults) and coarse
    variants = [("f32", {}), ("f16", {}), ("compact", {"entropy": True}), ("compact", {"entropy": False}),
                ("compact", {"entropy": True, **PRECISIONS["coarse"]})]
    timing = dict(threads=1, statistic="median", repeats=repeats)
    for data in data_sets:
        ds = data_set(data, n)
        g = ds.gaussians
        pkt = GaussianPacket("641", "650", 1, 1, 100_000_000, np.eye(4), ROI_MIN, ROI_MAX, g)
        sent = Reference.of(g, ds.decision) if agreement else None
        for name, bits in compact_field_bits(g, ROI_MIN, ROI_MAX).items():
            emit("codec_field_bytes_per_gaussian", bits / 8 / max(len(g), 1), "B", codec="compact", data=data,
                 n=len(g), field=name, entropy=True)  # fmt: skip
        for codec, options in variants:
            ctx = {"codec": codec, "data": data, "n": len(g), **options}
            signed = encode(pkt, codec=codec, signer=signer, **options)
            emit("codec_bytes_per_gaussian", len(signed) / len(g), "B", **ctx, signed=True)
            unsigned = encode(pkt, codec=codec, **options)
            t_enc = median_time(lambda: encode(pkt, codec=codec, **options), repeats)  # noqa: B023
            t_dec = median_time(lambda: decode(unsigned), repeats)  # noqa: B023
            emit("codec_encode_gaussians_per_s", len(g) / t_enc, "1/s", **ctx, **timing)
            emit("codec_decode_gaussians_per_s", len(g) / t_dec, "1/s", **ctx, **timing)
            emit("codec_encode_decode_gaussians_per_s", len(g) / (t_enc + t_dec), "1/s", **ctx, **timing)
            t_sign = median_time(lambda: signer.sign(unsigned), repeats)  # noqa: B023
            seq = iter(range(2, 10**6))
            msgs = [encode(GaussianPacket("641", "650", 1, next(seq), 100_000_000, np.eye(4), ROI_MIN, ROI_MAX, g[:0]),
                           signer=signer) for _ in range(repeats + 2)]  # fmt: skip
            t_verify = median_time(lambda: signer.public_key.verify(signed[-64:], signed[:-64]), repeats)  # noqa: B023
            emit("codec_sign_ms", t_sign * 1e3, "ms", **ctx, bytes=len(unsigned), statistic="median", repeats=repeats)
            emit("codec_verify_ms", t_verify * 1e3, "ms", **ctx, bytes=len(signed), statistic="median", repeats=repeats)
            verifier = Verifier(registry)
            t_small = median_time(
                lambda msgs=msgs, verifier=verifier: decode(msgs.pop(), verifier=verifier), repeats
            )
            emit("codec_verify_empty_packet_ms", t_small * 1e3, "ms", **ctx, statistic="median", repeats=repeats)
            decoded = decode(unsigned).gaussians
            reference = g
            if codec == "compact" and options.get("entropy", True):
                order = compact_order(g, ROI_MIN, ROI_MAX, mean_bits=options.get("mean_bits"))
                reference = g[torch.from_numpy(order)]
            for name, value in field_errors(reference, decoded).items():
                emit(
                    "codec_field_error_max",
                    value,
                    name.rsplit("_", 1)[-1] if "_" in name else "1",
                    field=name,
                    **ctx,
                )
            if agreement:
                emit_agreement(sent, decoded, ds.decision, **ctx)


def run_selection(repeats: int, fractions: tuple[float, ...] = (0.25, 0.5)) -> None:
    """The sender's cost of budgeted selection, per policy: ranking and select_for_budget (compact,
    signed) of a learned encoder's full frame of 6,400 Gaussians (the sender's own frame standing in
    for the receiver's: the size a sender faces when a receiver's ROI covers its whole view)."""
    from vogs_cp.protocol import POLICIES, packet_size, rank

    encoded, _, cameras = encoder_frames("learned")
    torch.set_num_threads(1)  # as in every agent process (and loading the encoder may change it)
    g = encoded.gaussians
    view = camera_view(cameras)
    signer = Signer("641", generate_keypair()[0])
    fields = dict(sender="641", receiver="650", frame=1, seq=1, t_capture_ns=100_000_000, sender_pose=np.eye(4),
                  roi_min=ROI_MIN, roi_max=ROI_MAX)  # fmt: skip
    full = len(encode(GaussianPacket(gaussians=g, **fields), codec="compact", signer=signer))
    for policy in POLICIES:
        ctx = dict(policy=policy, n=len(g), data="learned", statistic="median", repeats=repeats)
        t_rank = median_time(lambda: rank(g, policy, seed=1, receiver_view=view), repeats)  # noqa: B023
        emit("selection_rank_ms", t_rank * 1e3, "ms", **ctx)
        for fraction in fractions:
            budget = int(fraction * full)
            select = lambda: select_for_budget(g, budget, fields, policy=policy, codec="compact", signer=signer,  # noqa: E731, B023
                                               seed=1, receiver_view=view)  # fmt: skip
            subset = select().gaussians
            t_select = median_time(select, repeats)
            emit("selection_compact_ms", t_select * 1e3, "ms", **ctx, budget_bytes=budget, fraction=fraction,
                 kept=len(subset), fixed_bytes=packet_size(0, codec="compact", template=fields))  # fmt: skip


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=25_600)
    parser.add_argument("--repeats", type=int, default=7, help="timed runs per figure (their median)")
    parser.add_argument("--data", nargs="+", choices=("scene", "uniform", "oracle", "learned"),
                        default=["scene", "uniform", "oracle", "learned"])  # fmt: skip
    parser.add_argument("--no-agreement", action="store_true", help="skip splatting (faster)")
    parser.add_argument("--no-selection", action="store_true", help="skip timing the selection policies")
    args = parser.parse_args()
    assert set(CODECS) == {"f32", "f16", "compact"}
    run(args.n, args.repeats, args.data, not args.no_agreement)
    if not args.no_selection:
        run_selection(args.repeats)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
