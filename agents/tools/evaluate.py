"""Score a checkpoint on a split without processes (`vogs-cp eval`): the paper's Table 1, its BEV table
and its communication-volume table (``TABLES``).

Every variant is scored on the collaborative ground truth of the dataset's ego (the same voxels for all,
so the columns compare); "single (ego GT)" is the single-agent model on the ego's own GT, the
single-agent setting of the paper.

- ``table1``: IoU, mIoU, per-class and BEV IoU of single, zero-shot, naive and learned fusion.
- ``bev``: the BEV IoU (vehicle, road, other: ``OccupancyMetric``'s, as summary.json's ``bev``) of the
  same variants with 2 agents (the ego and its nearest CAV) and with every CAV in range, on the same
  ground truth. Without --data, on ``BEV_SPLIT``: 2 to 7 CAVs per scenario, generated once into the cache.
- ``volume``: what a message weighs at the checkpoint's count of Gaussians and at a quarter of it: the
  packets a run's senders would send the ego (``agents.runtime.sender.Sender.package``: moved, culled to
  its ROI, encoded, signed), their MB and Gaussians, and the learned fusion of them as decoded.
- ``ablation``: the paper's ablation (Gaussians, rho, pooling): single and learned fusion of the checkpoint
  (the reference) and of each variant of ``agents.tools.ablation.ROWS`` (fine-tunes in the user's cache,
  or fusion settings changed at inference).
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from vogs_cp.errors import VogsCpError
from vogs_cp_core import CLASS_NAMES, EMPTY_LABEL

if TYPE_CHECKING:
    from vogs_cp.agents.tools.train_data import EgoSample

log = logging.getLogger(__name__)

TABLES = ("table1", "bev", "volume", "ablation")
VARIANTS = ("single", "zero-shot", "naive", "learned")
CLASS_LABELS = tuple(range(1, EMPTY_LABEL))  # the 12 classes, 1 to 12 (0 unknown, 13 empty)
BEV_KEYS = ("vehicle", "road", "other")  # vogs_cp_core.metrics.BEV_CLASSES
# The paper's Table 1 (Semantic-OPV2V): GSFormer single agent, then zero-shot, naive and learned fusion.
PAPER = {
    "single": {"iou": 67.76, "miou": 29.20, "per_class": (3.84, 14.10, 68.97, 5.94, 79.37, 70.55, 12.54, 49.25, 30.79, 15.01, 0.0, 0.0)},
    "zero-shot": {"iou": 67.88, "miou": 30.54, "per_class": (3.91, 17.29, 72.00, 8.44, 81.35, 68.91, 13.72, 49.56, 30.49, 20.78, 0.0, 0.0)},
    "naive": {"iou": 70.10, "miou": 36.02, "per_class": (7.18, 25.66, 76.05, 12.67, 78.60, 75.88, 16.42, 57.14, 35.25, 41.00, 6.35, 0.0)},
    "learned": {"iou": 72.87, "miou": 37.44, "per_class": (9.61, 29.20, 74.51, 12.19, 83.05, 78.22, 20.43, 60.49, 36.45, 32.50, 8.26, 4.35)},
}  # fmt: skip
# The paper's BEV table (tab:bev_semantic_iou), IoU %: its learned fusion ("Ours") and the two baselines it
# quotes, with 2 agents and with up to 7; CoBEVT has no "others".
PAPER_BEV = {
    "2": {"learned": {"vehicle": 70.25, "road": 82.69, "other": 79.37},
          "CoHFF": {"vehicle": 47.40, "road": 63.36, "other": 40.27},
          "CoBEVT": {"vehicle": 46.13, "road": 52.41, "other": None}},
    "all": {"learned": {"vehicle": 75.30, "road": 84.96, "other": 80.19},
            "CoHFF": {"vehicle": 64.44, "road": 57.28, "other": 45.89},
            "CoBEVT": {"vehicle": 60.40, "road": 63.00, "other": None}},
}  # fmt: skip
PAPER_BEV_LEARNED = PAPER_BEV["all"]["learned"]  # up to 7 agents: Table 1's BEV rows
# The paper's communication-volume table (tab:communication_volume): MB per message, IoU and mIoU of its
# learned fusion at 25,600 Gaussians per agent and at a quarter of them, and CoHFF's.
PAPER_VOLUME = {"25600": {"mb": 1.07, "iou": 72.87, "miou": 37.44}, "6400": {"mb": 0.27, "iou": 72.42, "miou": 36.02},
                "CoHFF": {"mb": 0.78, "iou": 50.46, "miou": 34.16}}
VOLUME_CODECS = ("f32", "compact")  # the paper's accounting (96 bytes a Gaussian) and the project's wire codec

# The split of the BEV table (`--table bev` without --data): 2 to 7 CAVs per scenario, each count in two
# towns of seed 37 (the training towns are of seeds 11 and 13, Table 1's test towns of 29, the default
# scenario of 7), drawn as Table 1's (6 frames 1 s apart, 384 x 288 images); generated once into the
# user's cache (scenarios.default.cached_town).
BEV_SPLIT = {"name": "bev-2to7cavs-seed37", "seed": 37, "n_cavs": (2, 7), "n_frames": 6, "frame_step": 10,
             "splits": {"test": 12}, "image_size": (384, 288)}

SenderChoice = Callable[["EgoSample"], Sequence[int]]  # which of a sample's others send


def every_sender(sample: EgoSample) -> range:
    """Every CAV in range sends (Table 1)."""
    return range(len(sample.others))


def nearest_sender(sample: EgoSample) -> tuple[int, ...]:
    """Only the CAV nearest the ego sends (2-D distance between the LiDARs, as the communication range;
    the first in id order on a tie): the BEV table's 2 agents."""
    if not sample.others:
        return ()
    ego_xy = sample.ego.lidar_to_world[:2, 3]
    dist = [float(torch.linalg.norm(o.lidar_to_world[:2, 3] - ego_xy)) for o in sample.others]
    return (min(range(len(dist)), key=dist.__getitem__),)


class _Models:
    """The encoders, the fusion module and the splat of one checkpoint, and the variants they support."""

    def __init__(self, ckpt: dict, device: str) -> None:
        from vogs_cp.agents.checkpoints import encoder_from_checkpoint, fusion_from_checkpoint, splat_radius
        from vogs_cp_core import VoxelGrid
        from vogs_cp_core.splatting import EmptyGaussian

        self.grid = VoxelGrid()
        self.device = device
        self.radius = splat_radius(ckpt)
        self.encoders = {"single": encoder_from_checkpoint(ckpt).to(device)}
        if "naive_encoder" in ckpt:
            self.encoders["naive"] = encoder_from_checkpoint(ckpt, variant="naive").to(device)
        self.fusion = fusion_from_checkpoint(ckpt).to(device) if "fusion" in ckpt else None
        self.variants = [v for v in VARIANTS
                         if (v != "naive" or "naive" in self.encoders) and (v != "learned" or self.fusion)]
        self.empties = {k: EmptyGaussian(weight=float(m.empty_weight.detach())) for k, m in self.encoders.items()}

    def labels(self, g, which: str) -> torch.Tensor:
        from vogs_cp_core import logits_to_labels, splat

        return logits_to_labels(splat(g.to("cpu"), self.grid, empty=self.empties[which], radius_sigmas=self.radius))

    def encode(self, sample, which: str = "single") -> list:
        """Every CAV of the sample through one encoder -> [the ego's Gaussians, each other's in its own frame]."""
        from vogs_cp.agents.tools.training import encode

        return encode(self.encoders[which], [sample.ego, *sample.others], torch.device(self.device))


def _progress(items, desc: str):
    from tqdm import tqdm

    return tqdm(items, desc=desc, dynamic_ncols=True, leave=False)


@torch.no_grad()
def evaluate(ckpt: dict, samples: list, *, device: str = "cpu") -> dict:
    """Scores of every variant the checkpoint supports over the samples -> {name: OccupancyMetric.compute()}."""
    return evaluate_senders(ckpt, samples, {"all": every_sender}, device=device)["all"]


@torch.no_grad()
def evaluate_senders(ckpt: dict, samples: list, senders: Mapping[str, SenderChoice], *, device: str = "cpu",
                     desc: str = "eval") -> dict:
    """Table 1's scores for each choice of senders -> {choice: {variant: OccupancyMetric.compute()}}.

    Every CAV is encoded once per sample; each choice fuses only the sets of the CAVs it picks, scored on
    the same collaborative ground truth (of every CAV in range), so the choices compare voxel for voxel.
    """
    from vogs_cp.agents.tools.training import received_in_ego_frame
    from vogs_cp_core import OccupancyMetric
    from vogs_cp_core.fusion import fuse_variant

    models = _Models(ckpt, device)
    metrics = {name: {v: OccupancyMetric() for v in [*models.variants, "single (ego GT)"]} for name in senders}
    for s in _progress(samples, desc):
        per_encoder = {}
        for name in models.encoders:
            gs = models.encode(s, name)
            per_encoder[name] = (gs[0], received_in_ego_frame(gs[1:], s.others, s.ego, models.grid))
        ego, received = per_encoder["single"]
        single = models.labels(ego, "single")
        fused_labels: dict[tuple[int, ...], dict[str, torch.Tensor]] = {}  # choices that pick the same CAVs share
        for name, choose in senders.items():
            keep = tuple(choose(s))
            if keep not in fused_labels:
                picked = [received[i] for i in keep]
                out = {"zero-shot": models.labels(fuse_variant("zero-shot", ego, picked), "single")}
                if "naive" in models.variants:
                    n_ego, n_received = per_encoder["naive"]
                    out["naive"] = models.labels(fuse_variant("naive", n_ego, [n_received[i] for i in keep]), "naive")
                if "learned" in models.variants:
                    out["learned"] = models.labels(fuse_variant("learned", ego, picked, fusion=models.fusion), "single")
                fused_labels[keep] = out
            m = metrics[name]
            m["single"].update(single, s.gt_collab)
            m["single (ego GT)"].update(single, s.gt_ego)
            for variant, labels in fused_labels[keep].items():
                m[variant].update(labels, s.gt_collab)
    return {name: {v: m.compute() for v, m in by_variant.items()} for name, by_variant in metrics.items()}


def most_opaque(g, n: int | None):
    """The `n` most opaque of a set, in their order (None or at least its size: all of it): what the
    runtime's learned encoder keeps under --max-gaussians (agents/runtime/models.py, LearnedEncoder.finish)."""
    if n is None or n >= len(g):
        return g
    return g[torch.topk(g.opacities, n, sorted=False).indices.sort().values]


@torch.no_grad()
def evaluate_volume(ckpt: dict, samples: list, frames: Sequence[tuple[int, tuple[int, ...]]], *,
                    counts: Sequence[int], codecs: Sequence[str] = VOLUME_CODECS, device: str = "cpu") -> list[dict]:
    """The communication-volume rows: one per count of Gaussians per agent and codec.

    For each sample every CAV keeps its `counts` most opaque Gaussians (``most_opaque``, the ego too, as
    a run with --max-gaussians); every other CAV packages them for the ego as a run's sender does
    (``Sender.package``: unbudgeted, signed); the ego fuses what the packets decode to with the learned
    fusion. `frames`: each sample's frame index and its scenario's capture times (the packet header's).
    Row: gaussians, codec, messages, MB and Gaussians per message (means), bytes per Gaussian, and the
    IoU and mIoU of the fused scene and of the ego alone.
    """
    from vogs_cp import protocol
    from vogs_cp.agents.runtime.sender import Sender
    from vogs_cp.scenarios.opv2v import COMM_RANGE_M
    from vogs_cp_core import OccupancyMetric
    from vogs_cp_core.fusion import fuse_variant

    models = _Models(ckpt, device)
    if models.fusion is None:
        raise VogsCpError("--table volume scores the learned fusion: this checkpoint has no fusion module")
    keys = [(n, c) for n in counts for c in codecs]
    fused = {k: OccupancyMetric() for k in keys}
    single = {n: OccupancyMetric() for n in counts}
    sent = {k: [0, 0, 0] for k in keys}  # messages, bytes, Gaussians
    signers: dict[str, protocol.Signer] = {}

    def sender(cav: str, codec: str, capture_ns: tuple[int, ...]) -> Sender:
        if cav not in signers:
            signers[cav] = protocol.Signer(cav, os.urandom(32))  # a run's key is fresh too; a signature is 64 bytes
        # a run's defaults: the selection policy and seed only act under a budget, which is none here
        return Sender(cav, models.grid, protocol.CodecSpec(codec), protocol.DEFAULT_POLICY, 0, COMM_RANGE_M, (0.0, 0.0), signers[cav],
                      capture_ns=capture_ns)

    for s, (frame, capture_ns) in _progress(list(zip(samples, frames, strict=True)), "volume"):
        gs = models.encode(s)
        beacon = sender(s.ego.cav_id, codecs[0], capture_ns).beacon(frame, s.ego.lidar_to_world, {})
        for n in counts:
            own, others = most_opaque(gs[0], n), [most_opaque(g, n) for g in gs[1:]]
            single[n].update(models.labels(own, "single"), s.gt_collab)
            for codec in codecs:
                received = []
                for cav, g in zip(s.others, others, strict=True):
                    out = sender(cav.cav_id, codec, capture_ns).package(frame, cav.lidar_to_world, g, beacon)
                    received.append(protocol.decode(out.data).gaussians)
                    tally = sent[(n, codec)]
                    tally[0] += 1
                    tally[1] += out.record.bytes
                    tally[2] += out.record.n_gaussians
                labels = models.labels(fuse_variant("learned", own, received, fusion=models.fusion), "single")
                fused[(n, codec)].update(labels, s.gt_collab)
    rows = []
    singles = {n: m.compute() for n, m in single.items()}
    for n, codec in keys:
        messages, n_bytes, n_gauss = sent[(n, codec)]
        scores = fused[(n, codec)].compute()
        rows.append({"gaussians": n, "codec": codec, "messages": messages,
                     "mb_per_message": n_bytes / messages / 1e6 if messages else None,
                     "gaussians_per_message": n_gauss / messages if messages else None,
                     "bytes_per_gaussian": n_bytes / n_gauss if n_gauss else None,
                     "iou": scores["iou"], "miou": scores["miou"],
                     "iou_single": singles[n]["iou"], "miou_single": singles[n]["miou"]})
    return rows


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
    for key in BEV_KEYS:
        cells = [_fmt(results[v]["bev"].get(key)) for v in ours]
        pap = [_fmt(PAPER_BEV_LEARNED[key]) if v == "learned" else "" for v in paper]
        lines.append("| " + " | ".join([f"BEV {key}", *cells, *pap]) + " |")
    lines += ["", "IoU in percent, accumulated over all frames; n/a: class absent from GT and prediction.",
              "Paper: Semantic-OPV2V (Table 1; BEV: Table 2, up to 7 agents)."]
    return "\n".join(lines) + "\n"


BEV_COLUMNS = ("method", "agents", "vehicle", "road", "other", "iou", "miou")


def bev_rows(results: Mapping[str, Mapping[str, dict]], *, most_agents: int) -> list[dict]:
    """The BEV table's rows from ``evaluate_senders``' {"2": ..., "all": ...}: ours (single once, then each
    fused variant with 2 agents and with all in range), then the paper's; columns ``BEV_COLUMNS``."""
    rows = []
    settings = (("2", "2"), ("all", f"up to {most_agents}"))
    ours = [("single", "1", results["all"]["single"])]
    ours += [(v, agents, results[key][v]) for key, agents in settings for v in VARIANTS[1:] if v in results[key]]
    for variant, agents, scores in ours:
        rows.append({"method": variant, "agents": agents, **{k: scores["bev"].get(k) for k in BEV_KEYS},
                     "iou": scores["iou"], "miou": scores["miou"]})
    for key, agents in (("2", "2"), ("all", "up to 7")):
        for method, bev in PAPER_BEV[key].items():
            rows.append({"method": f"paper: {'ours, learned' if method == 'learned' else method}", "agents": agents,
                         **bev, "iou": None, "miou": None})
    return rows


# What each variant's row is, encoder and fusion (the checkpoint's encoders are vision-only)
VARIANT_LABELS = {"single": "single: vision encoder, ego alone", "zero-shot": "zero-shot: vision encoder, stacking",
                  "naive": "naive: naive-fusion encoder, stacking", "learned": "learned: vision encoder, learned fusion"}


def bev_markdown(rows: Sequence[dict], *, title: str) -> str:
    head = ["method (encoder, fusion)", "agents", "BEV vehicle", "BEV road", "BEV others", "IoU", "mIoU"]
    lines = [f"### {title}", "", "| " + " | ".join(head) + " |", "|---|---|" + "---:|" * (len(head) - 2)]
    for r in rows:
        paper = r["method"].startswith("paper")
        cells = [_fmt(r[k]) if r[k] is not None or not paper else "-" for k in BEV_COLUMNS[2:]]
        cells[-2:] = ["" if paper else c for c in cells[-2:]]
        lines.append("| " + " | ".join([VARIANT_LABELS.get(r["method"], r["method"]), r["agents"], *cells]) + " |")
    lines += ["", "BEV IoU in percent, accumulated over all frames: a column is vehicle if any of its voxels is, "
                  "else road, else other if any is occupied (vogs_cp_core.metrics); IoU and mIoU are the 3-D ones.",
              "2 agents: the ego and its nearest CAV; every row is scored on the collaborative ground truth of every "
              "CAV in range.", "Paper: Semantic-OPV2V (tab:bev_semantic_iou); CoBEVT has no others class."]
    return "\n".join(lines) + "\n"


VOLUME_COLUMNS = ("gaussians", "codec", "messages", "mb_per_message", "gaussians_per_message", "bytes_per_gaussian",
                  "iou", "miou", "iou_single", "miou_single")


def volume_markdown(rows: Sequence[dict], *, title: str, anchors: int) -> str:
    head = ["Gaussians per agent", "codec", "MB / message", "Gaussians / message", "bytes / Gaussian", "IoU",
            "mIoU", "IoU single", "mIoU single", "paper: Gaussians", "paper MB", "paper IoU", "paper mIoU"]
    lines = [f"### {title}", "", "| " + " | ".join(head) + " |", "|" + "---:|" * 2 + "---:|" * (len(head) - 2)]
    lines[-1] = "|---:|---|" + "---:|" * (len(head) - 2)
    for r in rows:
        share = "paper" if r["codec"] == "f32" and r["gaussians"] in (anchors, anchors // 4) else None
        pap = ["", "", "", ""]
        if share:
            key = "25600" if r["gaussians"] == anchors else "6400"
            p = PAPER_VOLUME[key]
            pap = [f"{int(key):,}", f"{p['mb']:.2f}", _fmt(p["iou"]), _fmt(p["miou"])]
        mb = "n/a" if r["mb_per_message"] is None else f"{r['mb_per_message']:.3f}"
        per_msg = "n/a" if r["gaussians_per_message"] is None else f"{r['gaussians_per_message']:,.0f}"
        per_g = "n/a" if r["bytes_per_gaussian"] is None else f"{r['bytes_per_gaussian']:.1f}"
        lines.append("| " + " | ".join([f"{r['gaussians']:,}", r["codec"], mb, per_msg, per_g, _fmt(r["iou"]),
                                         _fmt(r["miou"]), _fmt(r["iou_single"]), _fmt(r["miou_single"]), *pap]) + " |")
    c = PAPER_VOLUME["CoHFF"]
    lines.append("| " + " | ".join(["paper: CoHFF", "", "", "", "", "", "", "", "", "", f"{c['mb']:.2f}",
                                     _fmt(c["iou"]), _fmt(c["miou"])]) + " |")
    lines += ["", "Encoder: the checkpoint's vision encoder, each agent keeping its N most opaque Gaussians; fusion: "
                  "learned (IoU, mIoU) or none (single: the ego alone at the same N); collaborative ground truth.",
              "Messages: every in-range CAV's packet to the ego, unbudgeted and signed, as a run's sender makes it "
              "(moved into the ego's frame, culled to its ROI), fused as decoded; MB = 10^6 bytes.",
              f"The paper's rows beside ours: its 25,600 Gaussians beside the checkpoint's {anchors:,}, and its "
              f"6,400 (a quarter) beside {anchors // 4:,}, f32 being its accounting (24 floats a Gaussian).",
              "Paper: Semantic-OPV2V (tab:communication_volume)."]
    return "\n".join(lines) + "\n"


def evaluate_split(data: str | Path, *, split: str, ckpt_path: str | None, device: str,
                   max_frames: int | None = None, gt_mode: str = "surface", table: str = "table1",
                   gaussians: Sequence[int | None] | None = None,
                   codecs: Sequence[str] = VOLUME_CODECS, ablation_dir: str | Path | None = None) -> tuple[str, dict]:
    """One table (``TABLES``) of a checkpoint (None: the shipped one) on one split -> (markdown, the JSON
    payload). gaussians, codecs: the volume table's counts per agent (None: the checkpoint's own; default
    its own and a quarter) and codecs; ablation_dir: the ablation's fine-tuned checkpoints (None:
    ``agents.tools.ablation.default_dir()``)."""
    from vogs_cp.agents.checkpoints import checkpoint_label, encoder_from_checkpoint, load_checkpoint
    from vogs_cp.agents.tools.train_data import split_index
    from vogs_cp.agents.tools.training import load_samples
    from vogs_cp_core import VoxelGrid

    if table not in TABLES:
        raise VogsCpError(f"--table {table!r}: expected one of {', '.join(TABLES)}")
    ckpt = load_checkpoint(ckpt_path)
    encoder_cfg = encoder_from_checkpoint(ckpt).cfg
    anchors = encoder_cfg.num_gaussians
    counts: list[int] = []
    if table == "volume":
        counts = [anchors if n is None else int(n) for n in (gaussians or (None, anchors // 4))]
        if any(n < 1 or n > anchors for n in counts):
            raise VogsCpError(f"--gaussians {','.join(map(str, counts))}: the checkpoint's encoder makes {anchors} "
                              f"Gaussians per frame; give counts from 1 to {anchors} (the most opaque are kept)")
    samples = load_samples(data, split=split, image_size=encoder_cfg.image_size, grid=VoxelGrid(), egos="dataset",
                           max_frames=max_frames, gt_mode=gt_mode)
    name = checkpoint_label(ckpt_path)
    title = f"{_shown(data)} split {split}: {len(samples)} ego frames, checkpoint {name}"
    if gt_mode != "surface":
        title += f", {gt_mode}-space ground truth (unknown voxels masked)"
    payload = {"table": table, "data": str(data), "split": split, "frames": len(samples), "ckpt": name}
    if gt_mode != "surface":
        payload["gt"] = gt_mode
    agents = [1 + len(s.others) for s in samples]
    if table == "table1":
        results = evaluate(ckpt, samples, device=device)
        return to_markdown(results, title=title), {**payload, "results": results, "paper": PAPER}
    if table == "ablation":
        from vogs_cp.agents.tools import ablation

        folder = Path(ablation_dir) if ablation_dir is not None else ablation.default_dir()
        rows = ablation.evaluate_ablation(samples, reference=ckpt_path, ablation_dir=folder, data=str(data),
                                          device=device)
        title += f", ablation checkpoints in {_shown(folder)}"
        return (ablation.ablation_markdown(rows, title=title),
                {**payload, "ablation_dir": str(folder), "columns": list(ablation.COLUMNS), "rows": rows,
                 "paper": [dict(zip(("gaussians", "radius", "attention", "miou", "iou"), r, strict=True))
                           for r in ablation.PAPER_ABLATION]})
    if table == "bev":
        results = evaluate_senders(ckpt, samples, {"2": nearest_sender, "all": every_sender}, device=device,
                                   desc="bev")
        most = max(agents, default=1)
        rows = bev_rows(results, most_agents=most)
        title += f", {min(agents, default=1)} to {most} agents in range (mean {sum(agents) / max(1, len(agents)):.2f})"
        return bev_markdown(rows, title=title), {**payload, "agents_in_range": agents, "columns": list(BEV_COLUMNS),
                                                 "rows": rows, "results": results, "paper": PAPER_BEV}
    jobs = split_index(data, split=split, egos="dataset", max_frames=max_frames)  # the samples' own frames, in order
    frames = [(sc.timestamps.index(ts), tuple(sc.t_capture_ns(i) for i in range(len(sc.timestamps))))
              for sc, _, ts in jobs]
    rows = evaluate_volume(ckpt, samples, frames, counts=counts, codecs=codecs, device=device)
    return (volume_markdown(rows, title=title, anchors=anchors),
            {**payload, "anchors": anchors, "columns": list(VOLUME_COLUMNS), "rows": rows, "paper": PAPER_VOLUME})


def _shown(data: str | Path) -> str:
    """A dataset root as a title names it: an absolute one under the home folder as ~/..., else as given."""
    if not Path(data).is_absolute():
        return str(data)
    try:
        return str(Path("~") / Path(data).resolve().relative_to(Path.home().resolve()))
    except ValueError:
        return str(data)


def bev_split(*, progress: bool = True) -> Path:
    """The dataset root of ``BEV_SPLIT``, generated into the user's cache on first use."""
    from vogs_cp.scenarios.default import cached_town

    return cached_town(**BEV_SPLIT, progress=progress)


def write_evaluation(out: Path, markdown: str, payload: dict) -> tuple[Path, Path]:
    """OUT.md and OUT.json."""
    out.parent.mkdir(parents=True, exist_ok=True)
    md_path, json_path = out.with_suffix(".md"), out.with_suffix(".json")
    md_path.write_text(markdown)
    json_path.write_text(json.dumps(payload, indent=2, default=str) + "\n")
    return md_path, json_path
