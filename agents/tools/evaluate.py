"""Score single, zero-shot, naive and learned fusion on a split, as the paper's Table 1 (`vogs-cp eval`).

Every variant is scored on the collaborative ground truth of the dataset's ego (the same voxels for all,
so the columns compare); "single (ego GT)" is the single-agent model on the ego's own GT, the
single-agent setting of the paper.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import torch

from vogs_cp_core import CLASS_NAMES, EMPTY_LABEL

log = logging.getLogger(__name__)

VARIANTS = ("single", "zero-shot", "naive", "learned")
CLASS_LABELS = tuple(range(1, EMPTY_LABEL))  # the 12 classes, 1 to 12 (0 unknown, 13 empty)
# The paper's Table 1 (Semantic-OPV2V): GSFormer single agent, then zero-shot, naive and learned fusion.
PAPER = {
    "single": {"iou": 67.76, "miou": 29.20, "per_class": (3.84, 14.10, 68.97, 5.94, 79.37, 70.55, 12.54, 49.25, 30.79, 15.01, 0.0, 0.0)},
    "zero-shot": {"iou": 67.88, "miou": 30.54, "per_class": (3.91, 17.29, 72.00, 8.44, 81.35, 68.91, 13.72, 49.56, 30.49, 20.78, 0.0, 0.0)},
    "naive": {"iou": 70.10, "miou": 36.02, "per_class": (7.18, 25.66, 76.05, 12.67, 78.60, 75.88, 16.42, 57.14, 35.25, 41.00, 6.35, 0.0)},
    "learned": {"iou": 72.87, "miou": 37.44, "per_class": (9.61, 29.20, 74.51, 12.19, 83.05, 78.22, 20.43, 60.49, 36.45, 32.50, 8.26, 4.35)},
}  # fmt: skip
PAPER_BEV_LEARNED = {"vehicle": 75.30, "road": 84.96, "other": 80.19}  # up to 7 agents


@torch.no_grad()
def evaluate(ckpt: dict, samples: list, *, device: str = "cpu") -> dict:
    """Scores of every variant the checkpoint supports over the samples -> {name: OccupancyMetric.compute()}."""
    from vogs_cp.agents.checkpoints import encoder_from_checkpoint, fusion_from_checkpoint, splat_radius
    from vogs_cp.agents.tools.training import encode, received_in_ego_frame
    from vogs_cp_core import OccupancyMetric, VoxelGrid, logits_to_labels, splat
    from vogs_cp_core.fusion import fuse_variant
    from vogs_cp_core.splatting import EmptyGaussian

    grid = VoxelGrid()
    radius = splat_radius(ckpt)
    encoders = {"single": encoder_from_checkpoint(ckpt).to(device)}
    if "naive_encoder" in ckpt:
        encoders["naive"] = encoder_from_checkpoint(ckpt, variant="naive").to(device)
    fusion = fusion_from_checkpoint(ckpt).to(device) if "fusion" in ckpt else None
    variants = [v for v in VARIANTS if (v != "naive" or "naive" in encoders) and (v != "learned" or fusion)]
    metrics = {v: OccupancyMetric() for v in [*variants, "single (ego GT)"]}
    empties = {k: EmptyGaussian(weight=float(m.empty_weight)) for k, m in encoders.items()}

    def labels(g, which: str):
        return logits_to_labels(splat(g.to("cpu"), grid, empty=empties[which], radius_sigmas=radius))

    from tqdm import tqdm

    for s in tqdm(samples, desc="eval", dynamic_ncols=True, leave=False):
        per_encoder = {}
        for name, model in encoders.items():
            gs = encode(model, [s.ego, *s.others], torch.device(device))
            per_encoder[name] = (gs[0], received_in_ego_frame(gs[1:], s.others, s.ego, grid))
        ego, received = per_encoder["single"]
        single = labels(ego, "single")
        metrics["single"].update(single, s.gt_collab)
        metrics["single (ego GT)"].update(single, s.gt_ego)
        metrics["zero-shot"].update(labels(fuse_variant("zero-shot", ego, received), "single"), s.gt_collab)
        if "naive" in metrics:
            n_ego, n_recv = per_encoder["naive"]
            metrics["naive"].update(labels(fuse_variant("naive", n_ego, n_recv), "naive"), s.gt_collab)
        if "learned" in metrics:
            fused = fuse_variant("learned", ego, received, fusion=fusion)
            metrics["learned"].update(labels(fused, "single"), s.gt_collab)
    return {name: m.compute() for name, m in metrics.items()}


def _fmt(v) -> str:
    return "n/a" if v is None else f"{v:.2f}"


def to_markdown(results: dict, *, title: str) -> str:
    """The Table 1 shape: IoU, mIoU, per-class IoU, then BEV IoU; measured columns, then the paper's."""
    ours = [v for v in (*VARIANTS, "single (ego GT)") if v in results]
    paper = list(VARIANTS)
    head = ["", *ours, *(f"paper {v}" for v in paper)]
    rows = [("IoU", "iou"), ("mIoU", "miou")]
    lines = [f"### {title}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, key in rows:
        lines.append("| " + " | ".join([name, *(_fmt(results[v][key]) for v in ours),
                                         *(_fmt(PAPER[v][key]) for v in paper)]) + " |")
    for name, key in (("Occupancy precision", "precision"), ("Occupancy recall", "recall")):
        cells = [_fmt(results[v].get(key)) for v in ours]
        lines.append("| " + " | ".join([name, *cells, *([""] * len(paper))]) + " |")
    for i, label in enumerate(CLASS_LABELS):
        name = CLASS_NAMES[label].capitalize()
        cells = [_fmt(results[v]["per_class"].get(label)) for v in ours]
        lines.append("| " + " | ".join([name, *cells, *(_fmt(PAPER[v]["per_class"][i]) for v in paper)]) + " |")
    for key in ("vehicle", "road", "other"):
        cells = [_fmt(results[v]["bev"].get(key)) for v in ours]
        pap = [_fmt(PAPER_BEV_LEARNED[key]) if v == "learned" else "" for v in paper]
        lines.append("| " + " | ".join([f"BEV {key}", *cells, *pap]) + " |")
    lines += ["", "IoU in percent, accumulated over all frames; n/a: class absent from GT and prediction.",
              "Paper: Semantic-OPV2V (Table 1; BEV: Table 2, up to 7 agents)."]
    return "\n".join(lines) + "\n"




def evaluate_split(data: str | Path, *, split: str, ckpt_path: str | None, device: str,
                   max_frames: int | None = None, gt_mode: str = "surface") -> tuple[str, dict]:
    """Table 1 of a checkpoint (None: the shipped one) on one split -> (markdown, the JSON payload)."""
    from vogs_cp.agents.checkpoints import checkpoint_label, encoder_from_checkpoint, load_checkpoint
    from vogs_cp.agents.tools.training import load_samples
    from vogs_cp_core import VoxelGrid

    ckpt = load_checkpoint(ckpt_path)
    image_size = encoder_from_checkpoint(ckpt).cfg.image_size
    samples = load_samples(data, split=split, image_size=image_size, grid=VoxelGrid(), egos="dataset",
                           max_frames=max_frames, gt_mode=gt_mode)
    results = evaluate(ckpt, samples, device=device)
    name = checkpoint_label(ckpt_path)
    title = f"{data} split {split}: {len(samples)} ego frames, checkpoint {name}"
    if gt_mode != "surface":
        title += f", {gt_mode}-space ground truth (unknown voxels masked)"
    payload = {"data": str(data), "split": split, "frames": len(samples), "ckpt": name,
               "results": results, "paper": PAPER}
    if gt_mode != "surface":
        payload["gt"] = gt_mode
    return to_markdown(results, title=title), payload


def write_evaluation(out: Path, markdown: str, payload: dict) -> tuple[Path, Path]:
    """OUT.md and OUT.json."""
    out.parent.mkdir(parents=True, exist_ok=True)
    md_path, json_path = out.with_suffix(".md"), out.with_suffix(".json")
    md_path.write_text(markdown)
    json_path.write_text(json.dumps(payload, indent=2, default=str) + "\n")
    return md_path, json_path
