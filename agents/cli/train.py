"""`vogs-cp train`: train the vision encoder (--stage single) or the cross-agent fusion (--stage collab).

Every flag but a few of the command's own (--resume, --preset, the encoder's size, --threads,
--log-level) is generated from a field of ``TrainConfig``: its name, type and default come from the
dataclass, only its help text is written here (``HELP``), so no default is written twice.
Several processes: ``torchrun --nproc-per-node N -m vogs_cp train ...`` (agents/tools/training.py).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import types
import typing

from vogs_cp.agents.tools.train_config import MATCHED, POOLINGS, SINGLE_GTS
from vogs_cp.errors import VogsCpError

log = logging.getLogger(__name__)

# TrainConfig field -> (flag, help). Fields absent here have no flag of their own (encoder_overrides:
# the encoder size group below).
HELP: dict[str, tuple[str, str]] = {
    "stage": ("--stage", "single: the image-to-Gaussian encoder; collab: fusion, from the single checkpoint"),
    "data": ("--data", "dataset root (OPV2V layout): its train split is trained on, --val-split validates"),
    "out": ("--out", "checkpoint to write; beside it OUT.state.pt (optimiser state, for --resume), "
                     "OUT.log.jsonl (one line per step and validation) and OUT's stem + .best.pt (best validation mIoU)"),
    "fusion": ("--fusion", "collab stage: the learned fusion module, or stacking trained end to end (naive)"),
    "init": ("--init", "collab stage: the single-agent checkpoint to start from; single stage: fine-tune its "
                       "encoder (fresh optimiser and schedule)"),
    "steps": ("--steps", "optimiser steps (the cosine ends there)"),
    "epochs": ("--epochs", "passes over the training frames; when given, it sets --steps"),
    "lr": ("--lr", "peak learning rate"),
    "weight_decay": ("--weight-decay", "AdamW weight decay (weights of 2 or more dimensions)"),
    "warmup": ("--warmup", "linear warm-up steps before the cosine decay"),
    "clip": ("--clip", "gradient-norm clip"),
    "accum": ("--accum", "micro-batches accumulated per optimiser step"),
    "batch": ("--batch", "global micro-batch: frames per micro-batch over all processes (a multiple of their "
                         "number); the single stage runs each process's share through the encoder in one forward"),
    "num_gaussians": ("--num-gaussians", "P anchors (single stage; default EncoderConfig's); with --init, fewer "
                                         "than the checkpoint's keeps the N whose Gaussians decide the most voxel "
                                         "labels on the training split"),
    "image_size": ("--image-size", "WxH the cameras are resized to (single stage from scratch; default "
                                   "EncoderConfig's)"),
    "radius_sigmas": ("--radius-sigmas", "splat truncation (single stage)"),
    "fusion_radius": ("--fusion-radius", "neighbourhood radius rho in m of the learned fusion (--stage collab "
                                         "--fusion learned; default: the --init checkpoint's, 0.4 for a new one)"),
    "pooling": ("--pooling", "how the learned fusion pools its neighbours' proposals: attention or mean "
                             "(--stage collab --fusion learned; default: the --init checkpoint's, attention for a "
                             "new one)"),
    "matched": ("--matched", "what the learned fusion does with a received Gaussian that has an ego Gaussian "
                             "within rho: absorb it into the ego's (the paper's update) or keep it beside them, "
                             "its opacity and semantics refined by a head of its own (--stage collab --fusion "
                             "learned; default: the --init checkpoint's, absorb for a new one)"),
    "joint": ("--joint", "collab stage, learned fusion: train the encoder with the module, end to end through "
                         "the fused scene (default: the module alone over the frozen encoder)"),
    "single_weight": ("--single-weight", "with --joint: weight of the ego's own Gaussians' loss (on --single-gt), "
                                         "which keeps the one encoder a single-agent one too"),
    "single_gt": ("--single-gt", "with --joint: the GT the ego's own Gaussians are scored on: its own (ego) or the "
                                 "collaborative one, what the `single` column is scored on (collab)"),
    "budget_augment": ("--budget-augment", "collab stage, learned fusion: probability that a frame's received "
                                           "sets are each cut to their first 15 to 40 %% by the lacks-rare ranking, "
                                           "as a byte budget leaves them"),
    "max_frames": ("--max-frames", "use at most this many training frames (evenly spaced)"),
    "val_split": ("--val-split", "split validated on every --val-every steps (loss and mIoU logged, the best "
                                 "checkpoint kept); 'none': no validation. Never test (read by `vogs-cp eval` only)"),
    "val_every": ("--val-every", "steps between validations (0: none)"),
    "val_frames": ("--val-frames", "validate on at most this many frames of --val-split (evenly spaced)"),
    "workers": ("--workers", "DataLoader worker processes decoding frames (0: in the training process)"),
    "amp": ("--amp", "bf16 autocast of the encoder on CUDA (ignored on the CPU)"),
    "seed": ("--seed", "seed of the initialisation and of the frame order"),
    "device": ("--device", "auto, cpu or cuda (auto: cuda when there is one)"),
    "checkpoint_every": ("--checkpoint-every", "steps between checkpoints"),
    "time_limit_s": ("--time-limit", "stop (and save) after this many seconds; the cosine follows the time"),
    "stop_at": ("--stop-at", "stop (and save) at this step, the schedule still that of --steps (resume later)"),
}
CHOICES = {"stage": ("single", "collab"), "fusion": ("learned", "naive"), "pooling": POOLINGS, "matched": MATCHED,
           "single_gt": SINGLE_GTS}
ENCODER_FLAGS = ("num_blocks", "embed_dim", "ffn_ratio", "feature_dim")  # EncoderConfig fields with a flag


def _image_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"image size must be WIDTHxHEIGHT, got {text!r}") from None
    if w < 16 or h < 16:
        raise argparse.ArgumentTypeError(f"image size must be at least 16x16, got {text!r}")
    return w, h


def _optional_split(text: str) -> str | None:
    return None if text.lower() in ("none", "") else text


class _Given(argparse.Action):
    """Stores the value and notes the flag as given on the command line (a preset leaves those alone)."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, self.const if self.nargs == 0 else values)
        given = set(getattr(namespace, "given", ()))
        namespace.given = given | {self.dest}


def _flag_type(name: str, annotation) -> typing.Callable | None:
    if name == "image_size":
        return _image_size
    if name == "val_split":
        return _optional_split
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    if isinstance(annotation, types.UnionType) or typing.get_origin(annotation) is typing.Union:
        annotation = args[0]
    return annotation


EXAMPLES = """\
examples:
  vogs-cp generate --out data/synth --seed 11 --scenarios-per-split train=12,validate=2,test=0
  vogs-cp train --stage single --data data/synth --out runs/single.pt --time-limit 3600
  vogs-cp train --stage collab --fusion learned --init runs/single.pt --data data/synth --out runs/collab.pt
  vogs-cp train --stage single --init runs/single.pt --num-gaussians 3600 --data data/synth --out runs/small.pt
  torchrun --nproc-per-node 4 -m vogs_cp train --preset paper --data /data/OPV2V --out runs/paper.pt --device cuda
(docs/training.md has the shipped checkpoint's recipe)
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from vogs_cp.agents.tools.train_config import PRESETS, TrainConfig

    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = EXAMPLES

    hints = typing.get_type_hints(TrainConfig)
    parser.set_defaults(given=set())
    for f in dataclasses.fields(TrainConfig):
        if f.name not in HELP:
            continue
        flag, text = HELP[f.name]
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        default = None if required else f.default
        shown = "x".join(map(str, default)) if isinstance(default, tuple) else default
        kwargs = {"dest": f.name, "action": _Given, "help": text if default is None else f"{text} (default {shown})"}
        if hints[f.name] is bool:
            kwargs.update(nargs=0, const=True, default=default)
            parser.add_argument(flag, **kwargs)
            parser.add_argument("--no-" + flag[2:], dest=f.name, action=_Given, nargs=0, const=False,
                                default=default, help=f"turn {flag} off")
            continue
        kwargs.update(type=_flag_type(f.name, hints[f.name]), required=required, choices=CHOICES.get(f.name))
        if not required:
            kwargs["default"] = default
        parser.add_argument(flag, **kwargs)
    parser.add_argument("--resume", action="store_true", help="continue the run whose checkpoint is --out, at its "
                        "step and position in the frame stream (on any number of processes)")
    parser.add_argument("--preset", choices=sorted(PRESETS), help=_preset_help(PRESETS["paper"]))
    size = parser.add_argument_group("encoder size (single stage from scratch; defaults: vogs_cp_core.encoder."
                                     "EncoderConfig's; a checkpoint given to --init brings its own, except that "
                                     "--num-blocks may keep fewer of its blocks)")
    size.add_argument("--num-blocks", type=int, help="refinement blocks; with --init, fewer than the checkpoint's "
                      "keeps its first N")
    size.add_argument("--embed-dim", type=int, help="the blocks' feature width")
    size.add_argument("--ffn-ratio", type=int, help="a block's feed-forward width, in embed dims")
    size.add_argument("--feature-dim", type=int, help="the feature pyramid's width")
    size.add_argument("--depthwise-backbone", action="store_true",
                      help="depthwise-separable 3 x 3 convolutions in the backbone (default: full ones)")
    parser.add_argument("--threads", type=int, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--log-level", default="INFO")


def _preset_help(paper: dict) -> str:
    enc = paper["encoder_overrides"]
    return (f"paper: the paper's configuration, for a GPU ({paper['num_gaussians']} Gaussians, {enc['num_blocks']} "
            f"refinement blocks, embed {enc['embed_dim']}, a {'-'.join(map(str, enc['backbone_channels']))} channel "
            f"backbone trained from scratch, {paper['image_size'][0]}x{paper['image_size'][1]} input, AdamW lr "
            f"{paper['lr']:g}, weight decay {paper['weight_decay']:g}, {paper['warmup']} warm-up steps then cosine, "
            f"batch {paper['batch']}, {paper['epochs']} epochs). A GPU configuration: one frame saves about 4.8 GiB "
            "for backward in float32 (measured on the CPU, bench/training.py --paper-memory), so batch 8 in one "
            "micro-batch is about 38 GiB before CUDA's own; --batch 4 --accum 2 halves it (docs/training.md). "
            "Flags given beside it win")


def config_from_args(args: argparse.Namespace):
    """The TrainConfig of parsed flags: the flags' values, the preset's where a flag was not given."""
    from vogs_cp.agents.tools.train_config import TrainConfig, preset_config

    for name in ("steps", "accum", "batch", "num_gaussians", "checkpoint_every"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            raise VogsCpError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    for name in ("workers", "val_every"):
        if getattr(args, name) < 0:
            raise VogsCpError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    if args.num_gaussians is not None and (args.stage == "collab" or args.resume):
        raise VogsCpError(f"--num-gaussians: with {'--stage collab' if args.stage == 'collab' else '--resume'} the "
                          "anchors are the checkpoint's; give it to a single stage (from scratch, or with --init to "
                          "keep fewer of a checkpoint's anchors)")
    values = {name: getattr(args, name) for name in HELP}
    cfg = TrainConfig(**values, encoder_overrides=_encoder_overrides(args))
    if args.preset:
        cfg = preset_config(cfg, args.preset, given=args.given)
    return cfg


def main(args: argparse.Namespace) -> int:
    import torch

    from vogs_cp.agents.tools.training import train

    if args.threads:
        torch.set_num_threads(args.threads)
    ckpt = train(config_from_args(args), resume=args.resume)
    if int(os.environ.get("RANK", "0")) != 0:  # under torchrun rank 0 alone writes and reports
        return 0
    history = ckpt.get("history", {})
    log.info("wrote %s (%s)", args.out, ", ".join(f"{k}: {v['metrics']}" for k, v in history.items()))
    return 0


def _encoder_overrides(args: argparse.Namespace) -> dict:
    """The encoder size flags given -> EncoderConfig fields; refused where the architecture comes from a
    checkpoint (--stage collab, --init, --resume)."""
    given = {name: getattr(args, name) for name in ENCODER_FLAGS if getattr(args, name) is not None}
    for name, value in given.items():
        if value < 1:
            raise VogsCpError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
    if args.depthwise_backbone:
        given["depthwise_backbone"] = True
    source = "--stage collab" if args.stage == "collab" else "--init" if args.init else "--resume" if args.resume else None
    if source == "--init" and set(given) == {"num_blocks"}:  # a smaller encoder from the first blocks of --init's
        return given
    if given and source is not None:
        flags = ", ".join(f"--{name.replace('_', '-')}" for name in given)
        raise VogsCpError(f"{flags}: with {source} the encoder's size is the checkpoint's; give them to a single "
                          "stage trained from scratch")
    return given
