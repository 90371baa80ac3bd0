"""What each way the real-time clock degrades a frame costs, against the frame as the virtual clock scores it.
One JSON line per (way, lag): the rows of one lag score the same frames, lag to the last.

    .venv/bin/python bench/degraded_frames.py [--frames 20] [--lags 1,2] [--ckpt CKPT] [--fallback fast]

In-process, no Zenoh, the figures do not depend on the machine: the default scenario's first ``--frames``
frames, the ego's and every neighbour's frame t encoded by the learned encoder (``--ckpt``, default the
shipped checkpoint), the neighbours' sets moved into the ego's frame t and culled to its grid (what a sender
sends without a budget, f32), fused by the learned fusion and splatted, against the collaborative GT of t,
as a run scores (the ``fresh`` row is the virtual clock's run to within the order of float sums). The
``frame`` of a row (docs/RUNTIME.md, "One frame t under the real-time clock"):

- ``fresh``: the ego's own Gaussians of frame t;
- ``moved``: its own of frame t - lag, moved by inv(pose_t) pose_(t - lag): the ego's encoder never took t;
- ``unmoved``: its own of t - lag as they were (wrong for a moving ego; a reference only);
- ``fallback_ego``: its own of t made by the ``--fallback`` checkpoint, fused by that checkpoint's fusion
  with the neighbours' sets of the run's checkpoint (an ego on its fallback);
- ``fallback_senders``: the run's own and fusion, the neighbours' sets made by the fallback (senders on it);
- ``fallback_all``: every vehicle and the fusion on the fallback.

``gt_moved`` rows score the ground truth of t - lag, each labelled voxel's centre moved the same way,
against the ground truth of t: the ceiling of any moved prediction. The default GT (``surface``) holds the
voxels this frame's LiDAR rays hit, so it changes from frame to frame even where the world does not.
"""

from __future__ import annotations

import argparse
import json

import torch

from vogs_cp.agents.checkpoints import checkpoint_label
from vogs_cp.agents.runtime.models import LearnedEncoder, make_fusion
from vogs_cp.scenarios import collaborative_gt, default_scenario, load_frame, load_lidar_pose, open_dataset
from vogs_cp_core import OccupancyMetric, VoxelGrid, cull_to_roi, relative_transform, transform_gaussians
from vogs_cp_core.splatting import EmptyGaussian, splat_labels


def moved_labels(labels: torch.Tensor, motion: torch.Tensor, grid: VoxelGrid, empty_label: int) -> torch.Tensor:
    """Labels [X, Y, Z] whose non-empty voxels' centres are moved by motion [4, 4] and put in the voxel
    they fall in (the last one wins); the rest empty."""
    idx = (labels != empty_label).nonzero()
    vmin = torch.tensor(grid.range_min, dtype=torch.float64)
    size = torch.tensor(grid.voxel_size, dtype=torch.float64)
    centres = vmin + (idx.double() + 0.5) * size
    to = torch.floor((centres @ motion[:3, :3].T + motion[:3, 3] - vmin) / size).long()
    inside = ((to >= 0) & (to < torch.tensor(labels.shape))).all(dim=1)
    out = torch.full_like(labels, empty_label)
    src, to = idx[inside], to[inside]
    out[to[:, 0], to[:, 1], to[:, 2]] = labels[src[:, 0], src[:, 1], src[:, 2]]
    return out


class _Model:
    """One checkpoint's encoder and fusion, and its sets of every frame: {cav: Gaussians} per frame."""

    def __init__(self, checkpoint: str | None) -> None:
        self.encoder = LearnedEncoder(checkpoint=checkpoint)
        self.fusion = make_fusion("learned", checkpoint=checkpoint)
        self.empty = EmptyGaussian(weight=self.encoder.empty_weight)
        self.sets: list[dict] = []

    def labels(self, g) -> torch.Tensor:
        return splat_labels(g, VoxelGrid(), empty=self.empty, radius_sigmas=self.encoder.radius_sigmas)[0]


def _scores(metric: OccupancyMetric) -> dict:
    r = metric.compute()
    return {"iou": round(r["iou"], 2), "miou": round(r["miou"], 2)}


def main(args: argparse.Namespace) -> None:
    lags = sorted({int(x) for x in args.lags.split(",")})
    scenario = open_dataset(default_scenario(progress=False)).scenarios[0]
    stamps, ego, grid = scenario.timestamps[: args.frames], scenario.ego_id, VoxelGrid()
    if len(stamps) <= max(lags):
        raise SystemExit(f"--frames {args.frames}: needs more frames than the largest lag ({max(lags)})")
    models = {"run": _Model(args.ckpt)}
    if args.fallback:
        models["fallback"] = _Model(args.fallback)
    poses, gts = [], []
    for ts in stamps:
        pose = {cav: load_lidar_pose(scenario, cav, ts).double() for cav in scenario.cav_ids}
        for model in models.values():
            model.sets.append({cav: model.encoder.encode(load_frame(scenario, cav, ts,
                                                                     image_size=model.encoder.image_size)).gaussians
                               for cav in scenario.cav_ids})
        poses.append(pose)
        gts.append(collaborative_gt(scenario, ego, ts, grid))

    def received(model: _Model, t: int) -> list:
        return [cull_to_roi(transform_gaussians(g, relative_transform(poses[t][cav], poses[t][ego])),
                            grid.range_min, grid.range_max)[0] for cav, g in model.sets[t].items() if cav != ego]

    def score(metrics: dict, name: str, own_model: _Model, own, senders: _Model, t: int) -> None:
        with torch.no_grad():
            fused = own_model.fusion(own, received(senders, t)).gaussians
        single, collab = metrics.setdefault(name, (OccupancyMetric(), OccupancyMetric()))
        single.update(own_model.labels(own), gts[t])
        collab.update(own_model.labels(fused), gts[t])

    run, fallback = models["run"], models.get("fallback")
    context = {"data": "default scenario", "gt": "surface", "encoder": "learned", "fusion": "learned",
               "checkpoint": checkpoint_label(args.ckpt),
               "fallback": None if args.fallback is None else checkpoint_label(args.fallback)}
    empty_label = int(gts[0].max())  # the GT's empty class, the largest label
    for lag in lags:
        metrics: dict[str, tuple[OccupancyMetric, OccupancyMetric]] = {}
        gt_moved, gt_unmoved = OccupancyMetric(), OccupancyMetric()
        for t in range(lag, len(stamps)):
            motion = torch.linalg.inv(poses[t][ego]) @ poses[t - lag][ego]
            score(metrics, "fresh", run, run.sets[t][ego], run, t)
            score(metrics, "moved", run, transform_gaussians(run.sets[t - lag][ego], motion), run, t)
            score(metrics, "unmoved", run, run.sets[t - lag][ego], run, t)
            if fallback is not None and lag == lags[0]:  # the fallback rows do not depend on the lag
                score(metrics, "fallback_ego", fallback, fallback.sets[t][ego], run, t)
                score(metrics, "fallback_senders", run, run.sets[t][ego], fallback, t)
                score(metrics, "fallback_all", fallback, fallback.sets[t][ego], fallback, t)
            gt_moved.update(moved_labels(gts[t - lag], motion, grid, empty_label), gts[t])
            gt_unmoved.update(gts[t - lag], gts[t])
        for name, (single, collab) in metrics.items():
            print(json.dumps({"metric": "degraded_frame_scores", "frame": name, "single": _scores(single),
                              "collaborative": _scores(collab), "lag": lag, "frames": len(stamps) - lag,
                              **context}), flush=True)
        for name, metric in (("moved", gt_moved), ("unmoved", gt_unmoved)):
            print(json.dumps({"metric": "gt_moved_scores", "gt_of_earlier_frame": name, **_scores(metric),
                              "lag": lag, "frames": len(stamps) - lag, "data": "default scenario", "gt": "surface"}),
                  flush=True)


def _parse() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=20, help="the default scenario's first N frames (20: a run's)")
    parser.add_argument("--lags", default="1,2", help="comma-separated: frames between the own set and the frame")
    parser.add_argument("--ckpt", default=None, help="the run's learned encoder and fusion (default: shipped)")
    parser.add_argument("--fallback", default="fast", help="the fallback checkpoint of the fallback rows "
                                                           "(default fast, as --fallback auto; 'none': no such rows)")
    args = parser.parse_args()
    args.fallback = None if args.fallback == "none" else args.fallback
    return args


if __name__ == "__main__":
    main(_parse())
