"""The paper's ablation (tab:ablation_gauss_radius_attention) on this project's checkpoints: the number of
Gaussians, the fusion's neighbourhood radius rho and its pooling rule (attention or mean).

``ROWS`` are the table's rows. The reference is the shipped checkpoint (4,800 Gaussians, rho 0.4 m,
attention). Two rows change a fusion setting of the shipped weights at inference only (rho 0.8, mean
pooling: no training); the others are fine-tunes of the shipped checkpoint made by `vogs-cp train`, each
``STEPS`` optimiser steps of the same schedule (``TRAIN_ARGS``), written to ``default_dir()`` (the user's
cache) by

    python -m vogs_cp.agents.tools.ablation --data data/synth            # every missing checkpoint
    python -m vogs_cp.agents.tools.ablation --data data/synth --dry-run  # the commands only

and read by `vogs-cp eval --table ablation --data data/synth --split test` (``evaluate_ablation``). The
fine-tuned reference (``ft-ref``: the shipped settings, the same steps) separates what a setting changes
from what the extra steps do. 2,400 Gaussians: a single-stage fine-tune keeping 2,400 of the shipped
encoder's anchors (``--num-gaussians``: those that decide the most voxel labels on the training split),
the shipped fusion module put beside it (``graft_fusion``: the module is per Gaussian, it does not depend
on their number), then the same learned-fusion fine-tune as the other rows.
"""

from __future__ import annotations

import argparse
import logging
import shlex
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger(__name__)

STEPS = 60  # optimiser steps of every fine-tune (each stage of the 2,400 row too)
RANK_FRAMES = 108  # the 2,400 row's single stage: its anchors ranked on (and trained on) a quarter of the 432 frames
# the schedule of every fine-tune: the shipped recipe's learning rate and batch (docs/training.md), fewer steps
TRAIN_ARGS = ("--lr", "1e-3", "--warmup", "10", "--steps", str(STEPS), "--val-split", "none")
COLLAB_ARGS = ("--stage", "collab", "--fusion", "learned", "--batch", "2")
SHIPPED = "agents/weights/vogs_cp.pt"  # checkpoints.DEFAULT_CKPT's file, as a path for --init


@dataclass(frozen=True)
class Row:
    """One row: name; ckpt, the file name of its checkpoint in the ablation folder (None: the shipped one);
    fusion, settings of the learned fusion changed at evaluation (inference only); what it varies, for the
    table; train, how its checkpoint is made (``commands``)."""

    name: str
    label: str
    ckpt: str | None = None
    fusion: dict = field(default_factory=dict)
    train: tuple[str, ...] = ()  # the learned-fusion fine-tune's own flags
    gaussians: int | None = None  # a single-stage fine-tune to this many anchors first


ROWS = (
    Row("shipped", "shipped checkpoint (reference)"),
    Row("rho0.8-inference", "rho 0.8 m at inference (shipped weights, no training)", fusion={"radius": 0.8}),
    Row("mean-inference", "mean pooling at inference (shipped weights, no training)", fusion={"pooling": "mean"}),
    Row("ft-ref", f"fine-tuned {STEPS} steps, shipped settings", ckpt="ft-ref.pt"),
    Row("ft-rho0.8", f"fine-tuned {STEPS} steps, rho 0.8 m", ckpt="ft-rho0.8.pt", train=("--fusion-radius", "0.8")),
    Row("ft-mean", f"fine-tuned {STEPS} steps, mean pooling", ckpt="ft-mean.pt", train=("--pooling", "mean")),
    Row("ft-rho0.8-mean", f"fine-tuned {STEPS} steps, rho 0.8 m, mean pooling", ckpt="ft-rho0.8-mean.pt",
        train=("--fusion-radius", "0.8", "--pooling", "mean")),
    Row("ft-2400", f"fine-tuned {STEPS} + {STEPS} steps, 2,400 Gaussians", ckpt="ft-2400.pt", gaussians=2400),
)


def default_dir() -> Path:
    """Where the fine-tuned checkpoints live: <user cache>/vogs-cp/ablation/<the shipped checkpoint's sha256,
    first 12 digits>, so that the fine-tunes of another shipped checkpoint are never read as this one's."""
    import hashlib

    from vogs_cp.agents.checkpoints import shipped_checkpoint
    from vogs_cp.scenarios import cache_root

    shipped = shipped_checkpoint()
    digest = hashlib.sha256(shipped.read_bytes()).hexdigest()[:12] if shipped is not None else "none"
    return cache_root() / "ablation" / digest


def commands(row: Row, *, data: str, out_dir: Path, init: str = SHIPPED, threads: int | None = None) -> list[list[str]]:
    """The commands that make ``row``'s checkpoint (none for a row of the shipped weights); threads: torch's
    CPU threads of each training run (default torch's choice)."""
    if row.ckpt is None:
        return []
    out = out_dir / row.ckpt
    train = ["vogs-cp", "train", "--data", data, *TRAIN_ARGS, *(("--threads", str(threads)) if threads else ())]
    if row.gaussians is None:
        return [[*train, *COLLAB_ARGS, "--init", init, "--out", str(out), *row.train]]
    single, grafted = out.with_name(f"{out.stem}-single.pt"), out.with_name(f"{out.stem}-grafted.pt")
    return [[*train, "--stage", "single", "--init", init, "--num-gaussians", str(row.gaussians),
             "--max-frames", str(RANK_FRAMES), "--out", str(single)],
            ["python", "-m", "vogs_cp.agents.tools.ablation", "--graft", str(single), init, str(grafted)],
            [*train, *COLLAB_ARGS, "--init", str(grafted), "--out", str(out), *row.train]]


def graft_fusion(encoder_ckpt: str | Path, fusion_ckpt: str | None, out: str | Path) -> None:
    """encoder_ckpt (a single-stage output) with the learned fusion module of fusion_ckpt -> out."""
    from vogs_cp.agents.checkpoints import load_checkpoint, save_checkpoint

    ckpt, source = load_checkpoint(str(encoder_ckpt)), load_checkpoint(fusion_ckpt)
    ckpt["fusion"], ckpt["fusion_config"] = source["fusion"], source["fusion_config"]
    ckpt.setdefault("history", {})["collab-learned"] = source.get("history", {}).get("collab-learned", {})
    save_checkpoint(Path(out), ckpt)


# The paper's ablation table as printed (Semantic-OPV2V; its learned fusion): Gaussians, rho (m), attention
# pooling (else mean), mIoU, IoU.
PAPER_ABLATION = (
    (6400, 0.4, False, 35.50, 71.81),
    (6400, 0.8, False, 36.02, 72.42),
    (25600, 0.4, False, 37.01, 73.49),
    (25600, 0.4, True, 37.44, 72.87),
    (25600, 0.8, False, 36.81, 72.28),
    (25600, 0.8, True, 37.06, 73.03),
)
COLUMNS = ("row", "label", "ckpt", "gaussians", "radius", "pooling", "steps", "iou_single", "miou_single",
           "iou", "miou")


def row_checkpoint(row: Row, *, reference: str | None, ablation_dir: Path) -> tuple[str | None, dict | None]:
    """(the checkpoint's path or None for the reference, its dict with the row's fusion settings applied),
    or (the path, None) where its file is not made yet."""
    from vogs_cp.agents.checkpoints import load_checkpoint

    path = reference if row.ckpt is None else str(ablation_dir / row.ckpt)
    if row.ckpt is not None and not Path(path).is_file():
        return path, None
    ckpt = load_checkpoint(path)
    if row.fusion:
        if "fusion_config" not in ckpt:
            from vogs_cp.errors import VogsCpError

            raise VogsCpError(f"ablation row {row.name}: {path or 'the shipped checkpoint'} has no learned fusion")
        ckpt = {**ckpt, "fusion_config": {**ckpt["fusion_config"], **row.fusion}}
    return path, ckpt


def _steps(row: Row, ckpt: dict) -> str:
    """The fine-tune steps a row's checkpoint had beyond the shipped one, from its history."""
    if row.ckpt is None:
        return "0"
    history = ckpt.get("history", {})
    parts = [f"{history[k]['metrics']['steps']} {what}" for k, what in (("single-finetune", "single"),
                                                                      ("collab-learned", "fusion"))
             if k in history and (k != "single-finetune" or row.gaussians) and "metrics" in history[k]]
    return " + ".join(parts)


def evaluate_ablation(samples: list, *, reference: str | None, ablation_dir: Path, data: str,
                      device: str = "cpu", rows: tuple[Row, ...] = ROWS) -> list[dict]:
    """The ablation's rows on the samples: single and learned fusion (Table 1's scoring, every CAV in range,
    collaborative GT) of each row's checkpoint; a row whose checkpoint is not made has scores None and
    ``missing``, the commands that make it."""
    from vogs_cp.agents.checkpoints import encoder_from_checkpoint
    from vogs_cp.agents.tools.evaluate import _Models, _progress
    from vogs_cp.agents.tools.training import received_in_ego_frame
    from vogs_cp_core import OccupancyMetric
    from vogs_cp_core.fusion import fuse_variant

    out = []
    for row in rows:
        path, ckpt = row_checkpoint(row, reference=reference, ablation_dir=ablation_dir)
        entry = {"row": row.name, "label": row.label, "ckpt": path or "shipped"}
        if ckpt is None:
            entry.update({k: None for k in COLUMNS[3:]})
            entry["missing"] = [" ".join(c) for c in commands(row, data=data, out_dir=ablation_dir)]
            out.append(entry)
            continue
        models = _Models(ckpt, device)
        if models.fusion is None:
            from vogs_cp.errors import VogsCpError

            raise VogsCpError(f"ablation row {row.name}: {entry['ckpt']} has no learned fusion")
        enc = encoder_from_checkpoint(ckpt).cfg
        single, learned = OccupancyMetric(), OccupancyMetric()
        for s in _progress(samples, row.name):
            gs = models.encode(s)
            received = received_in_ego_frame(gs[1:], s.others, s.ego, models.grid)
            single.update(models.labels(gs[0], "single"), s.gt_collab)
            learned.update(models.labels(fuse_variant("learned", gs[0], received, fusion=models.fusion), "single"),
                           s.gt_collab)
        a, b = single.compute(), learned.compute()
        entry.update(gaussians=enc.num_gaussians, radius=models.fusion.radius, pooling=models.fusion.pooling,
                     steps=_steps(row, ckpt), iou_single=a["iou"], miou_single=a["miou"], iou=b["iou"],
                     miou=b["miou"])
        out.append(entry)
    return out


def ablation_markdown(rows: list[dict], *, title: str) -> str:
    def f(v) -> str:
        return "" if v is None else f"{v:.2f}"

    head = ["row", "Gaussians", "rho (m)", "pooling", "fine-tune steps", "IoU single", "mIoU single",
            "IoU learned", "mIoU learned"]
    lines = [f"### {title}", "", "| " + " | ".join(head) + " |", "|---|---:|---:|---|---|" + "---:|" * 4]
    for r in rows:
        if r["gaussians"] is None:
            make = f"not made: `python -m vogs_cp.agents.tools.ablation --data DATA --rows {r['row']}`"
            lines.append(f"| {r['label']} | {make} |" + " |" * 7)
            continue
        lines.append("| " + " | ".join([r["label"], f"{r['gaussians']:,}", f"{r['radius']:g}", r["pooling"], r["steps"],
                                         f(r["iou_single"]), f(r["miou_single"]), f(r["iou"]), f(r["miou"])]) + " |")
    for g, rho, attn, miou, iou in PAPER_ABLATION:
        lines.append(f"| paper | {g:,} | {rho:g} | {'attention' if attn else 'mean'} | | | | {iou:.2f} | {miou:.2f} |")
    lines += ["", "Encoder: each row's vision encoder (the shipped one but in the 2,400 row); fusion: single is the ego "
                  "alone, learned the row's learned fusion of every CAV in range; collaborative ground truth; IoU in "
                  "percent, accumulated over all frames.",
              "Inference rows change a fusion setting of the shipped weights with no training; fine-tuned rows are "
              "`vogs-cp train` runs from the shipped checkpoint (agents/tools/ablation.py).",
              "Paper: Semantic-OPV2V (tab:ablation_gauss_radius_attention; its unchecked Attn. column is mean pooling)."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m vogs_cp.agents.tools.ablation", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", help="dataset root with the train split (docs/training.md's data/synth)")
    parser.add_argument("--out-dir", type=Path, help="where the checkpoints go (default <user cache>/vogs-cp/ablation)")
    parser.add_argument("--rows", help="comma list of row names to make (default: every row with a checkpoint)")
    parser.add_argument("--threads", type=int, help="torch CPU threads of each training run (two rows at once on "
                                                     "2 cores: --threads 1 each)")
    parser.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")
    parser.add_argument("--graft", nargs=3, metavar=("ENCODER_CKPT", "FUSION_CKPT", "OUT"),
                        help="write ENCODER_CKPT with the learned fusion of FUSION_CKPT to OUT (a step of the 2,400 row)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if args.graft:
        graft_fusion(*args.graft)
        return 0
    if not args.data:
        parser.error("--data is needed")
    out_dir = args.out_dir or default_dir()
    wanted = set(args.rows.split(",")) if args.rows else {r.name for r in ROWS if r.ckpt}
    for row in ROWS:
        if row.name not in wanted or row.ckpt is None:
            continue
        if (out_dir / row.ckpt).is_file() and not args.dry_run:
            log.info("%s: %s exists, kept", row.name, out_dir / row.ckpt)
            continue
        for cmd in commands(row, data=args.data, out_dir=out_dir, threads=args.threads):
            log.info("%s%s", "would run: " if args.dry_run else "running: ", shlex.join(cmd))
            if not args.dry_run:
                out_dir.mkdir(parents=True, exist_ok=True)
                # the same commands, through this interpreter (its environment's vogs-cp)
                program = {"vogs-cp": [sys.executable, "-m", "vogs_cp"], "python": [sys.executable]}[cmd[0]]
                subprocess.run([*program, *cmd[1:]], check=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
