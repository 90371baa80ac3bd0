"""`vogs-cp eval`: one of the paper's tables of a checkpoint on a split (agents.tools.evaluate): Table 1,
the BEV table or the communication-volume table (--table); writes OUT.md and OUT.json."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from vogs_cp.cli import emit
from vogs_cp.errors import VogsCpError
from vogs_cp.scenarios.opv2v import GT_MODES

log = logging.getLogger(__name__)

TABLES = ("table1", "bev", "volume", "ablation")  # agents.tools.evaluate.TABLES, here without loading torch for --help
VOLUME_ONLY = ("gaussians", "codecs")

EXAMPLES = """\
examples:
  vogs-cp eval --data data/synth --split test --out runs/eval-test        # Table 1 of the shipped checkpoint
  vogs-cp eval --data data/synth --split test --ckpt runs/final.pt --out runs/eval-final
  vogs-cp eval --data data/synth --split test --gt observed --out runs/eval-observed
  vogs-cp eval --table bev --out runs/eval-bev          # BEV IoU, 2 agents and up to 7 (its split, made once)
  vogs-cp eval --table volume --data data/synth --split test --out runs/eval-volume   # MB per message
  vogs-cp eval --table ablation --data data/synth --split test --out runs/eval-ablation  # Gaussians, rho, pooling
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = EXAMPLES
    parser.add_argument("--table", choices=TABLES, default="table1",
                        help="table1: IoU, mIoU, per-class and BEV IoU of single, zero-shot, naive and learned "
                             "fusion (the default); bev: BEV IoU of the same with 2 agents (the ego and its nearest "
                             "CAV) and with every CAV in range; volume: MB and Gaussians per message and the "
                             "learned fusion's IoU at --gaussians per agent, for --codecs; ablation: single and "
                             "learned IoU / mIoU of --ckpt and of its variants (rho 0.8 m, mean pooling, 2,400 "
                             "Gaussians: agents/tools/ablation.py makes their checkpoints)")
    parser.add_argument("--data", help="dataset root (OPV2V layout); needed, except by --table bev, whose default "
                                       "is its split of 2 to 7 CAVs per scenario, generated once into the user's cache")
    parser.add_argument("--split", default="test", help="split to evaluate (default test)")
    parser.add_argument("--ckpt", help="checkpoint (default: the shipped one)")
    parser.add_argument("--out", help="write OUT.md and OUT.json (default ./eval-<split>, ./eval-<table>-<split>)")
    parser.add_argument("--max-frames", type=int, help="evaluate at most this many frames (evenly spaced)")
    parser.add_argument("--gt", choices=GT_MODES, default="surface",
                        help="ground truth: surface (unobserved voxels are empty, the default) or observed "
                             "(LiDAR ray-cast visibility: unobserved voxels are unknown and not scored)")
    parser.add_argument("--gaussians", help="--table volume: Gaussians per agent and frame, a comma list (each agent "
                                            "keeps its most opaque; default: the checkpoint's count and a quarter of it)")
    parser.add_argument("--codecs", help="--table volume: wire codecs, a comma list (default f32,compact: the paper's "
                                         "accounting and the project's compact codec)")
    parser.add_argument("--ablation-dir", help="--table ablation: the folder of its fine-tuned checkpoints (default "
                                               "<user cache>/vogs-cp/ablation, where agents/tools/ablation.py writes them)")
    parser.add_argument("--device", default="auto", help="auto, cpu or cuda")
    parser.add_argument("--threads", type=int, help="torch CPU threads")
    parser.add_argument("--log-level", default="INFO")


def check_args(args: argparse.Namespace) -> dict:
    """The flags' values for ``evaluate_split``, or a VogsCpError naming the flag that does not fit."""
    # the sweep's own lists: --gaussians and --codecs read and checked as there
    from vogs_cp.agents.tools.sweep import parse_axis

    if args.table != "volume":
        given = [f"--{name}" for name in VOLUME_ONLY if getattr(args, name) is not None]
        if given:
            raise VogsCpError(f"{' and '.join(given)}: only --table volume takes {'them' if len(given) > 1 else 'it'}, "
                              f"not --table {args.table}")
    if args.ablation_dir is not None and args.table != "ablation":
        raise VogsCpError(f"--ablation-dir: only --table ablation takes it, not --table {args.table}")
    if args.data is None and args.table != "bev":
        raise VogsCpError(f"--table {args.table} needs --data (a dataset root in the OPV2V layout)")
    if args.max_frames is not None and args.max_frames < 1:
        raise VogsCpError(f"--max-frames must be at least 1, got {args.max_frames}")
    out = {}
    if args.table == "ablation" and args.ablation_dir is not None:
        out["ablation_dir"] = args.ablation_dir
    if args.table == "volume":
        if args.gaussians is not None:
            out["gaussians"] = parse_axis("gaussians", args.gaussians)
        if args.codecs is not None:
            out["codecs"] = parse_axis("codecs", args.codecs)
    return out


def main(args: argparse.Namespace) -> int:
    options = check_args(args)

    import torch

    from vogs_cp.agents.checkpoints import resolve_device
    from vogs_cp.agents.runtime.heap import retain_freed_memory
    from vogs_cp.agents.tools.evaluate import bev_split, evaluate_split, write_evaluation

    retain_freed_memory()  # every frame reuses the last one's large blocks (agents/runtime/heap.py)
    if args.threads:
        torch.set_num_threads(args.threads)
    data = args.data if args.data is not None else bev_split()
    markdown, payload = evaluate_split(data, split=args.split, ckpt_path=args.ckpt,
                                       device=resolve_device(args.device), max_frames=args.max_frames,
                                       gt_mode=args.gt, table=args.table, **options)
    default_out = f"eval-{args.split}" if args.table == "table1" else f"eval-{args.table}-{args.split}"
    md_path, json_path = write_evaluation(Path(args.out or default_out), markdown, payload)
    emit(markdown)
    log.info("wrote %s and %s", md_path, json_path)
    return 0
