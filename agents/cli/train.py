"""`vogs-cp train`: train the vision encoder (--stage single) or the cross-agent fusion (--stage collab)."""

from __future__ import annotations

import argparse
import logging

from vogs_cp.errors import VogsCpError

log = logging.getLogger(__name__)


def _image_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"image size must be WIDTHxHEIGHT, got {text!r}") from None
    if w < 16 or h < 16:
        raise argparse.ArgumentTypeError(f"image size must be at least 16x16, got {text!r}")
    return w, h


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--stage", choices=("single", "collab"), required=True,
                        help="single: the image-to-Gaussian encoder; collab: fusion, from the single checkpoint")
    parser.add_argument("--data", required=True, help="dataset root (OPV2V layout; its train split is used)")
    parser.add_argument("--out", required=True, help="checkpoint to write (its optimiser state goes to OUT.state.pt)")
    parser.add_argument("--init", help="collab stage: the single-agent checkpoint to start from; single stage: fine-tune its "
                             "encoder (fresh optimiser and schedule)")
    parser.add_argument("--fusion", choices=("learned", "naive"), default="learned",
                        help="collab stage: the learned fusion module, or stacking trained end to end (naive)")
    parser.add_argument("--resume", action="store_true", help="continue the run whose checkpoint is --out")
    parser.add_argument("--steps", type=int, default=1000, help="optimiser steps (default 1000)")
    parser.add_argument("--lr", type=float, default=1e-3, help="peak learning rate (default 1e-3)")
    parser.add_argument("--weight-decay", type=float, default=0.01)
    parser.add_argument("--warmup", type=int, default=50, help="linear warm-up steps before the cosine decay")
    parser.add_argument("--clip", type=float, default=35.0, help="gradient-norm clip (default 35)")
    parser.add_argument("--accum", type=int, default=1, help="micro-batches accumulated per step")
    parser.add_argument("--batch", type=int, default=1, help="frames per micro-batch")
    parser.add_argument("--num-gaussians", type=int,
                        help="P anchors (single stage; default 6400); with --init, fewer than the checkpoint's keeps "
                             "the N whose Gaussians decide the most voxel labels on the training split")
    parser.add_argument("--image-size", type=_image_size, default=(192, 144), help="WxH the cameras are resized to")
    parser.add_argument("--radius-sigmas", type=float, default=3.0, help="splat truncation (single stage)")
    size = parser.add_argument_group("encoder size (single stage from scratch; a checkpoint given to --init "
                                     "brings its own, except that --num-blocks may keep fewer of its blocks)")
    size.add_argument("--num-blocks", type=int,
                      help="refinement blocks (default 3); with --init, fewer than the checkpoint's keeps its first N")
    size.add_argument("--embed-dim", type=int, help="the blocks' feature width (default 64)")
    size.add_argument("--ffn-ratio", type=int, help="a block's feed-forward width, in embed dims (default 2)")
    size.add_argument("--depthwise-backbone", action="store_true",
                      help="depthwise-separable 3 x 3 convolutions in the backbone (default: full ones)")
    parser.add_argument("--max-frames", type=int, help="use at most this many training frames (evenly spaced)")
    parser.add_argument("--time-limit", type=float, help="stop (and save) after this many seconds")
    parser.add_argument("--checkpoint-every", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="auto", help="auto, cpu or cuda (default auto)")
    parser.add_argument("--threads", type=int, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--log-level", default="INFO")


def main(args: argparse.Namespace) -> int:
    import torch

    from vogs_cp.agents.checkpoints import resolve_device
    from vogs_cp.agents.tools.training import TrainConfig, train

    if args.threads:
        torch.set_num_threads(args.threads)
    for name in ("steps", "accum", "batch", "num_gaussians", "checkpoint_every"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            raise VogsCpError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.num_gaussians is not None and (args.stage == "collab" or args.resume):
        raise VogsCpError(f"--num-gaussians: with {'--stage collab' if args.stage == 'collab' else '--resume'} the "
                          "anchors are the checkpoint's; give it to a single stage (from scratch, or with --init to "
                          "keep fewer of a checkpoint's anchors)")
    overrides = _encoder_overrides(args)
    cfg = TrainConfig(
        stage=args.stage, data=args.data, out=args.out, fusion=args.fusion, init=args.init, steps=args.steps,
        lr=args.lr, weight_decay=args.weight_decay, warmup=args.warmup, clip=args.clip, accum=args.accum,
        batch=args.batch, num_gaussians=args.num_gaussians, image_size=args.image_size,
        radius_sigmas=args.radius_sigmas, max_frames=args.max_frames, seed=args.seed,
        device=resolve_device(args.device), checkpoint_every=args.checkpoint_every, time_limit_s=args.time_limit,
        encoder_overrides=overrides,
    )
    ckpt = train(cfg, resume=args.resume)
    history = ckpt.get("history", {})
    log.info("wrote %s (%s)", args.out, ", ".join(f"{k}: {v['metrics']}" for k, v in history.items()))
    return 0


def _encoder_overrides(args: argparse.Namespace) -> dict:
    """The encoder size flags given -> EncoderConfig fields; refused where the architecture comes from a
    checkpoint (--stage collab, --init, --resume)."""
    given = {name: getattr(args, name) for name in ("num_blocks", "embed_dim", "ffn_ratio")
             if getattr(args, name) is not None}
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
