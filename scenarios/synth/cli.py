"""`vogs-cp generate`: write a synthetic town in the OPV2V on-disk format."""

from __future__ import annotations

import argparse

from vogs_cp.cli import emit
from vogs_cp.scenarios.errors import ScenarioError
from vogs_cp.scenarios.synth.spec import DEFAULT_IMAGE_SIZE, SPLIT_CODES


def parse_splits(text: str) -> dict[str, int]:
    """"2" -> 2 per train/validate/test; "train=4,validate=1,test=1" -> as written."""
    text = text.strip()
    try:
        if "=" not in text:
            n = int(text)
            return {split: n for split in SPLIT_CODES}
        out = {}
        for item in text.split(","):
            name, _, count = item.partition("=")
            out[name.strip()] = int(count)
        return out
    except ValueError:
        raise ScenarioError(f"--scenarios-per-split {text!r}: expected N or train=N,validate=N,test=N") from None


def parse_cavs(text: str) -> int | tuple[int, int]:
    """"3" -> 3 CAVs in every scenario; "2-7" -> the range (2, 7): scenario i of a split has 2 + i mod 6."""
    low, dash, high = text.strip().partition("-")
    try:
        return (int(low), int(high)) if dash else int(low)
    except ValueError:
        raise ScenarioError(f"--cavs {text!r}: expected N or LOW-HIGH, such as 3 or 2-7") from None


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ScenarioError(f"--image-size {text!r}: expected WxH, such as 400x300") from None
    return w, h


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="dataset root to write (<split>/<scenario>/...)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the town, its traffic and sensor noise: the same seed writes the same bytes "
                             "(default 0)")
    parser.add_argument("--cavs", default="3",
                        help="CAVs per scenario, 1-7, or a range LOW-HIGH: scenario i of each split has "
                             "LOW + i mod (HIGH - LOW + 1), so 2-7 over 6 scenarios gives each count once (default 3)")
    parser.add_argument("--frames", type=int, default=20, help="frames per scenario at 10 Hz (default 20)")
    parser.add_argument("--frame-step", type=int, default=1,
                        help="write every N-th 10 Hz frame, so few frames span a longer drive; their ids step by "
                             "2N, and a replay takes the common step as one 100 ms frame (default 1)")
    parser.add_argument("--scenarios-per-split", default="1",
                        help="N, or train=N,validate=N,test=N (default 1 per split)")
    parser.add_argument("--image-size", default=f"{DEFAULT_IMAGE_SIZE[0]}x{DEFAULT_IMAGE_SIZE[1]}",
                        help="camera images WxH; OPV2V's are 800x600 (default %(default)s)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--log-level", default="INFO", help="logging level (default INFO)")


def main(args: argparse.Namespace) -> int:
    from vogs_cp.scenarios.synth.generate import generate_town  # the renderer and numba: after parsing

    folders = generate_town(args.out, seed=args.seed, n_cavs=parse_cavs(args.cavs), n_frames=args.frames, frame_step=args.frame_step,
                            splits=parse_splits(args.scenarios_per_split), image_size=parse_size(args.image_size),
                            progress=not args.no_progress)
    for folder in folders:
        emit(str(folder))
    return 0
