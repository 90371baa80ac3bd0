"""Offline study of the budgeted selection policies on a split of Table 1, the way ``vogs-cp eval`` scores
it (no processes): what each policy keeps of the collaborative mIoU gain at a byte budget.

    .venv/bin/python bench/selection.py [--data data/synth] [--split train] [--budgets 12.8KB,15KB]
        [--precisions full,coarse] [--policies lacks-rare,lacks-rare-size] [--variants] [--bounds] [--codec compact]
        [--max-frames 32]

Every ego frame of the split (the dataset's ego, its neighbours in range) is encoded once with the
checkpoint's learned encoder; per budget, policy and precision each neighbour's set, moved into the
ego's frame and culled to its ROI, is cut to its share of the budget (an equal split between the
neighbours: the live allowance book gives the same under a binding budget), coded with ``--codec``, signed,
decoded, fused by the learned fusion module and splatted. One JSON line per setting: IoU, mIoU, mean bytes
and Gaussians per message, ``volume`` (the mean message over the unbudgeted full-precision one) and
``gain_kept`` ((mIoU - single) / (unbudgeted mIoU - single)). The figures do not depend on the machine.

``--variants`` adds the study that chose ``lacks-rare``'s form (``VARIANTS``): the rarity weight
sum_c p_c share_c^-alpha for alpha 0.5, 1, 1.5 and the resolution range at 5, 7.5, 10, 15 and 20 m
(``lacks-rare`` is alpha 1 at ``visibility.RARE_RANGE_M``), then one term at a time changed around it,
among them the Gaussian's volume to the powers 1/6 to 1/2 (``lacks-rare-size`` is lacks-rare times
volume^(1/6), ``visibility.SIZE_POWER``). Choose on ``--split train`` and ``--split validate``, confirm on
``--split test``.

``--bounds`` adds two rankings that know what a sender cannot know alone, to bound what a better ranking
could keep (``BOUNDS``): ``ego-labels`` puts last the Gaussians whose class the ego's own prediction already
has at their mean voxel (what a request map sent by the ego could tell its senders), ``gt-oracle`` puts
first those whose class the ground truth has at their mean voxel while the ego's prediction has not (the
ceiling of ranking Gaussians one by one); each is lacks-rare's order otherwise.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from vogs_cp import protocol
from vogs_cp.agents.config import ConfigError, parse_bytes
from vogs_cp.protocol import visibility
from vogs_cp.protocol.names import POLICIES, PRECISIONS
from vogs_cp_core import NUM_CLASSES, Gaussians, OccupancyMetric, VoxelGrid


@dataclass(frozen=True)
class FrameTruth:
    """What only the ``--bounds`` rankings read: the ego's own labels and the collaborative ground truth."""

    ego_labels: torch.Tensor  # [X, Y, Z] uint8
    gt: torch.Tensor  # [X, Y, Z] uint8
    grid: VoxelGrid


Order = Callable[[Gaussians, protocol.ReceiverView, FrameTruth], torch.Tensor]
BOUNDS = ("ego-labels", "gt-oracle")  # --bounds: bound_order's rankings


def variant_order(alpha: float = 1.0, range_m: float = 10.0, *, confidence_power: float = 1.0,
                  lacks_power: float = 1.0, share_floor: float = 0.0, hard: bool = False,
                  volume_power: float = 0.0) -> Order:
    """(1 - seen at ``range_m``)^lacks_power x confidence^confidence_power x sum_c p_c (share_c +
    share_floor)^-alpha x (s_x s_y s_z)^volume_power, ties as ``lacks_order``; hard: p one-hot at the
    largest class score. The defaults are ``lacks-rare``."""

    def order(g: Gaussians, view: protocol.ReceiverView, truth: FrameTruth | None = None) -> torch.Tensor:
        g = g.detach().to("cpu")
        if len(g) == 0:
            return torch.zeros(0, dtype=torch.int64)
        p = g.semantics.double()
        if hard:
            p = torch.nn.functional.one_hot(p.argmax(dim=1), p.shape[1]).double()
        p = p / p.sum(dim=1, keepdim=True).clamp_min(1e-12)
        weight = (p * (p.mean(dim=0) + share_floor).clamp_min(1e-12).pow(-alpha)).sum(dim=1)
        weight = weight * g.scales.double().prod(dim=1).pow(volume_power)
        confidence = (g.opacities * g.semantics.max(dim=1).values).double().numpy()
        seen = visibility.seen(g, dataclasses.replace(view, range_m=range_m)).numpy()
        score = (1.0 - seen) ** lacks_power * confidence**confidence_power * weight.numpy()
        return torch.from_numpy(np.lexsort((np.arange(len(g)), -confidence, -score)).astype(np.int64))

    return order


def bound_order(kind: str) -> Order:
    """lacks-rare's order with the Gaussians ``kind`` marks moved first: "ego-labels", those whose class the
    ego's own labels do not already have at their mean voxel; "gt-oracle", those whose class the ground truth
    has there and the ego's labels have not (module docstring). A Gaussian's class is its largest class score
    (never empty); one whose mean is outside the grid is never marked, so it goes after every marked one."""
    if kind not in BOUNDS:
        raise ValueError(f"bound_order: kind must be one of {BOUNDS}, got {kind!r}")
    lacks_rare = variant_order()

    def order(g: Gaussians, view: protocol.ReceiverView, truth: FrameTruth) -> torch.Tensor:
        base = lacks_rare(g, view)
        if len(g) == 0:
            return base
        g = g.detach().to("cpu")
        index, inside = truth.grid.point_to_index(g.means)
        index = torch.minimum(index.clamp_min(0), torch.tensor(truth.grid.shape) - 1)
        label = g.semantics[:, : NUM_CLASSES - 1].argmax(dim=1) + 1
        at = lambda volume: volume[index[:, 0], index[:, 1], index[:, 2]].long()  # noqa: E731
        marked = inside & (at(truth.ego_labels) != label)
        if kind == "gt-oracle":
            marked &= at(truth.gt) == label
        later = (~marked[base]).to(torch.int64).numpy()  # 0 for the marked: they go first, each part in base's order
        return base[torch.from_numpy(np.argsort(later, kind="stable"))]

    return order


# --variants: the alpha x range grid, then changes of one term at a time around lacks-rare (alpha 1, 10 m)
VARIANTS = {
    **{f"alpha={a},range_m={r}": dict(alpha=a, range_m=r) for a in (0.5, 1.0, 1.5) for r in (5.0, 7.5, 10.0, 15.0, 20.0)},
    "confidence^2": dict(confidence_power=2.0), "confidence^0.5": dict(confidence_power=0.5),
    "(1-seen)^2": dict(lacks_power=2.0), "(1-seen)^0.5": dict(lacks_power=0.5),
    "share floor 0.01": dict(share_floor=0.01), "share floor 0.03": dict(share_floor=0.03),
    "hard classes": dict(hard=True),
    **{f"x volume^({name})": dict(volume_power=power) for name, power in (("1/6", 1 / 6), ("1/4", 1 / 4),
                                                                         ("1/3", 1 / 3), ("1/2", 1 / 2))},
}


def main(args: argparse.Namespace) -> None:
    from tqdm import tqdm

    from vogs_cp.agents.checkpoints import (
        encoder_from_checkpoint,
        fusion_from_checkpoint,
        load_checkpoint,
        splat_radius,
    )
    from vogs_cp.agents.tools.training import encode, load_samples, received_in_ego_frame, receiver_view
    from vogs_cp_core import logits_to_labels, splat
    from vogs_cp_core.fusion import fuse_variant
    from vogs_cp_core.splatting import EmptyGaussian

    torch.set_num_threads(args.threads)
    ckpt = load_checkpoint(args.ckpt)
    encoder = encoder_from_checkpoint(ckpt).eval()
    fusion = fusion_from_checkpoint(ckpt).eval()
    grid, radius = VoxelGrid(), splat_radius(ckpt)
    empty = EmptyGaussian(weight=float(encoder.empty_weight.detach()))
    samples = load_samples(args.data, split=args.split, image_size=encoder.cfg.image_size, grid=grid, egos="dataset",
                           max_frames=args.max_frames)
    frames = []
    with torch.no_grad():
        for s in tqdm(samples, desc="encode", dynamic_ncols=True, leave=False):
            sets = encode(encoder, [s.ego, *s.others], torch.device("cpu"))
            view = receiver_view(s.ego)
            truth = FrameTruth(logits_to_labels(splat(sets[0], grid, empty=empty, radius_sigmas=radius)), s.gt_collab,
                               grid)
            frames.append((sets[0], received_in_ego_frame(sets[1:], s.others, s.ego, grid), view, truth))
    signer = protocol.Signer("642", protocol.generate_keypair()[0])
    fields = dict(sender="642", receiver="641", frame=0, seq=0, t_capture_ns=0, sender_pose=np.eye(4),
                  roi_min=tuple(grid.range_min), roi_max=tuple(grid.range_max))

    def labels(g: Gaussians) -> torch.Tensor:
        return logits_to_labels(splat(g, grid, empty=empty, radius_sigmas=radius))

    def score(budget: int | None, name: str, order: Order | None, options: dict) -> dict:
        metric, sizes, counts = OccupancyMetric(), [], []
        for ego, received, view, truth in frames:
            decoded = []
            for g in received:
                if budget is not None:
                    # a variant's own ranking replaces the policy's (then unused, any valid name)
                    ranking = None if order is None else order(g, view, truth)
                    policy = name if order is None else "lacks-rare"
                    chosen = protocol.select_for_budget(g, budget // len(received), fields, policy=policy,
                                                        codec=args.codec, signer=signer, receiver_view=view,
                                                        order=ranking, **options)
                    g, data = chosen.gaussians, chosen.data
                else:
                    data = protocol.encode(protocol.GaussianPacket(gaussians=g, **fields), codec=args.codec,
                                           signer=signer, **options)
                sizes.append(len(data))
                counts.append(len(g))
                decoded.append(protocol.decode(data).gaussians)
            with torch.no_grad():
                metric.update(labels(fuse_variant("learned", ego, decoded, fusion=fusion)), truth.gt)
        result = metric.compute()
        return {"iou": result["iou"], "miou": result["miou"], "bytes_per_message": float(np.mean(sizes)),
                "gaussians_per_message": float(np.mean(counts))}

    single = OccupancyMetric()
    for _, _, _, truth in frames:
        single.update(truth.ego_labels, truth.gt)
    single_miou = single.compute()["miou"]
    unbudgeted = score(None, "lacks", None, {})
    context = dict(data=str(args.data), split=args.split, frames=len(frames), encoder="learned", fusion="learned",
                   checkpoint=f"{args.ckpt or 'shipped'} (sha256 {_digest(args.ckpt)})", codec=args.codec)
    emit = lambda **row: print(json.dumps({**row, **context}), flush=True)  # noqa: E731
    emit(metric="single_miou", value=round(single_miou, 2))
    emit(metric="unbudgeted", **{k: round(v, 4) for k, v in unbudgeted.items()})
    candidates: list[tuple[str, Order | None]] = [(p, None) for p in args.policies]
    if args.variants:
        candidates += [(name, variant_order(**kw)) for name, kw in VARIANTS.items()]
    if args.bounds:
        candidates += [(name, bound_order(name)) for name in BOUNDS]
    gain = unbudgeted["miou"] - single_miou
    for budget in args.budgets:
        for precision in args.precisions:
            for name, order in candidates:
                row = score(budget, name, order, PRECISIONS[precision])
                emit(metric="selection", budget_bytes=budget, precision=precision, policy=name,
                     **{k: round(v, 4) for k, v in row.items()},
                     volume=round(row["bytes_per_message"] / unbudgeted["bytes_per_message"], 4),
                     gain_kept=round((row["miou"] - single_miou) / gain, 4) if gain > 0 else None)


def _digest(ckpt: str | None) -> str:
    """The first 8 hex digits of the checkpoint file's sha256 (the shipped one for None): rows name the weights."""
    import hashlib

    from vogs_cp.agents.checkpoints import checkpoint_path, shipped_checkpoint

    path = shipped_checkpoint() if ckpt is None else checkpoint_path(ckpt)
    return hashlib.sha256(path.read_bytes()).hexdigest()[:8]


def _parse() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="data/synth", help="a dataset with the split (README: vogs-cp generate)")
    parser.add_argument("--split", default="train")
    parser.add_argument("--ckpt", default=None, help="checkpoint (default: the shipped one)")
    parser.add_argument("--budgets", default="12.8KB,15KB", help="bytes per ego and frame, e.g. 12KB,15KB")
    parser.add_argument("--precisions", default=None,
                        help=f"compact only: from {', '.join(PRECISIONS)} (default full,coarse)")
    parser.add_argument("--policies", default="lacks-rare,lacks-rare-size", help=f"from {', '.join(POLICIES)}")
    parser.add_argument("--variants", action="store_true", help="also the alpha x range study of lacks-rare")
    parser.add_argument("--bounds", action="store_true", help="also the ego-labels and gt-oracle rankings (bounds)")
    parser.add_argument("--codec", default="compact", choices=("compact", "f32"), help="the packets' codec")
    parser.add_argument("--max-frames", type=int, default=32, help="ego frames, spread over the split")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    try:
        args.budgets = [parse_bytes(b, name="--budgets") for b in args.budgets.split(",")]
    except ConfigError as err:
        sys.exit(f"bench/selection.py: {err}")
    if args.codec == "f32" and args.precisions is not None:
        sys.exit("bench/selection.py: --precisions is compact's setting; f32 has none")
    args.precisions = (args.precisions or "full,coarse" if args.codec == "compact" else "full").split(",")
    args.policies = args.policies.split(",")
    for flag, given, known in (("--precisions", args.precisions, PRECISIONS), ("--policies", args.policies, POLICIES)):
        if unknown := [x for x in given if x not in known]:
            sys.exit(f"bench/selection.py: {flag}: unknown {', '.join(unknown)} (known: {', '.join(known)})")
    return args


if __name__ == "__main__":
    from vogs_cp.errors import VogsCpError

    try:
        main(_parse())
    except VogsCpError as err:
        sys.exit(f"bench/selection.py: {err}")
