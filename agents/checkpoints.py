"""The shipped weights: find, load and save checkpoints, build the encoder and the fusion module from one.

A checkpoint is one ``torch.save`` of plain tensors and JSON-able values, so that it loads with
``torch.load(weights_only=True)``:

    {"format": 1,
     "encoder_config": {...}, "encoder": state_dict,        # single-agent stage (also zero-shot)
     "naive_encoder": state_dict,                            # collab stage, --fusion naive (stacking)
     "fusion_config": {...}, "fusion": state_dict,           # collab stage, --fusion learned
     "splat": {"radius_sigmas": r},
     "history": {stage: {"config": {...}, "metrics": {...}}}}

The vehicle runtime, the evaluation and the trainer all load weights through this module; the
trainer (``agents.tools.training``) writes them.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import torch

from vogs_cp.errors import VogsCpError
from vogs_cp.protocol.names import VIRTUAL
from vogs_cp_core.encoder import EncoderConfig, GaussianEncoder
from vogs_cp_core.fusion import CrossAgentFusion

CHECKPOINT_FORMAT = 1
WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
SHIPPED_NAME = "vogs_cp.pt"


class CheckpointError(VogsCpError):
    """A checkpoint file is missing, unreadable or lacks the part asked for."""


class MissingCheckpointError(CheckpointError, FileNotFoundError):
    """No checkpoint at the given path, or none shipped."""


def shipped_checkpoint() -> Path | None:
    """The checkpoint shipped in the package (agents/weights/vogs_cp.pt), or None if there is none."""
    path = WEIGHTS_DIR / SHIPPED_NAME
    return path if path.is_file() else None


def shipped_names() -> dict[str, Path]:
    """The checkpoints shipped beside the default one, by the name `--ckpt NAME` takes: weights/vogs_cp_NAME.pt."""
    return {p.stem.removeprefix("vogs_cp_"): p for p in sorted(WEIGHTS_DIR.glob("vogs_cp_*.pt"))}


def checkpoint_path(path: str | Path) -> Path:
    """A file path, or the name of a checkpoint shipped beside the default one (``shipped_names``)."""
    text = str(path)
    named = shipped_names()
    if text in named and not Path(text).exists():
        return named[text]
    return Path(text).expanduser()


def checkpoint_label(path: str | Path | None) -> str:
    """How a report names a checkpoint: 'shipped', 'NAME (agents/weights/vogs_cp_NAME.pt)' or the path."""
    if path is None:
        return "shipped"
    named = shipped_names()
    if str(path) in named and checkpoint_path(path) == named[str(path)]:
        return f"{path} (agents/weights/{named[str(path)].name})"
    return str(path)


def load_checkpoint(path: str | Path | None = None) -> dict:
    """Read a checkpoint with torch.load(weights_only=True); path None means the shipped one, a bare name
    one shipped beside it (``checkpoint_path``)."""
    if path is None:
        path = shipped_checkpoint()
        if path is None:
            raise MissingCheckpointError(f"no checkpoint shipped in {WEIGHTS_DIR} (train one with `vogs-cp train`)")
    path = checkpoint_path(path)
    if not path.is_file():
        names = ", ".join(shipped_names())
        raise MissingCheckpointError(f"{path}: no such checkpoint file" + (f" (shipped by name: {names})" if names else ""))
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for truncated or foreign files
        raise CheckpointError(f"{path}: not a readable vogs-cp checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT or "encoder" not in ckpt:
        raise CheckpointError(f"{path}: not a vogs-cp checkpoint of format {CHECKPOINT_FORMAT}")
    return ckpt


def read_checkpoint(path: str | Path | None = None) -> dict:
    """``load_checkpoint``, read once per process while the file stays the same (path, size and mtime):
    a vehicle reads its checkpoint to choose its models, build its encoder and build its fusion, three
    reads of the same file otherwise (about 0.15 s of CPU each). The dict is shared: read it, never
    change it (training and evaluation use load_checkpoint, which returns a fresh one)."""
    found = shipped_checkpoint() if path is None else checkpoint_path(path)
    if found is None or not found.is_file():
        return load_checkpoint(path)  # its error
    stat = found.stat()
    return _read_once(str(found.resolve()), stat.st_mtime_ns, stat.st_size)


@functools.lru_cache(maxsize=4)
def _read_once(path: str, _mtime_ns: int, _size: int) -> dict:
    return load_checkpoint(path)


def save_checkpoint(path: str | Path, ckpt: dict) -> None:
    """Write atomically (a killed run never leaves a half-written checkpoint)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(ckpt, tmp)
    tmp.replace(path)


def encoder_from_checkpoint(ckpt: dict, *, variant: str = "single") -> GaussianEncoder:
    """The encoder of one variant: "single" (also zero-shot and learned) or "naive"."""
    key = {"single": "encoder", "zero-shot": "encoder", "learned": "encoder", "naive": "naive_encoder"}.get(variant)
    if key is None:
        raise CheckpointError(f"unknown encoder variant {variant!r} (single, zero-shot, naive, learned)")
    if key not in ckpt:
        raise CheckpointError(f"the checkpoint has no {key!r} (train it with `vogs-cp train --stage collab --fusion naive`)")
    model = GaussianEncoder(EncoderConfig.from_dict(ckpt["encoder_config"]))
    model.load_state_dict({k: v.float() for k, v in ckpt[key].items()})
    return model.eval()


def fusion_from_checkpoint(ckpt: dict) -> CrossAgentFusion:
    if "fusion" not in ckpt:
        raise CheckpointError("the checkpoint has no learned fusion (train it with `vogs-cp train --stage collab`)")
    module = CrossAgentFusion(**fusion_kwargs(ckpt["fusion_config"]))
    module.load_state_dict({k: v.float() for k, v in ckpt["fusion"].items()})
    return module.eval()


def fusion_kwargs(cfg: dict) -> dict:
    """CrossAgentFusion's keyword arguments from a checkpoint's ``fusion_config``."""
    out = dict(cfg)
    out["extent"] = tuple(out["extent"])
    # checkpoints from before these options had the first version's module
    out.setdefault("semantic_proposal", "uniform")
    out.setdefault("refine_unmatched", False)
    out.setdefault("absorb_matched", True)
    return out


def load_encoder(path: str | Path | None = None, *, variant: str = "single", device: str = "cpu") -> GaussianEncoder:
    """The trained encoder (eval mode); path None loads the shipped checkpoint."""
    return encoder_from_checkpoint(load_checkpoint(path), variant=variant).to(device)


def load_fusion(path: str | Path | None = None, *, device: str = "cpu") -> CrossAgentFusion:
    """The trained cross-agent fusion (eval mode); path None loads the shipped checkpoint."""
    return fusion_from_checkpoint(load_checkpoint(path)).to(device)


def splat_radius(ckpt: dict) -> float:
    """The splat truncation (in standard deviations) the checkpoint was trained with."""
    return float(ckpt.get("splat", {}).get("radius_sigmas", 3.0))


@dataclass(frozen=True)
class ModelChoice:
    """The models a run's `auto` settings resolve to, and what the resolution had to fall back on."""

    encoder: str  # "oracle" or "learned"
    fusion: str  # "single", "zero-shot" or "learned"
    anchors: int | None = None  # Gaussians per frame of the learned encoder (None: not learned)
    warnings: tuple[str, ...] = ()
    checkpoint: str | None = None  # the file the learned models load (absolute; None: no learned model)

    def checkpoint_name(self) -> str:
        """How a message names the checkpoint: 'the shipped checkpoint' or its path."""
        shipped = shipped_checkpoint()
        if self.checkpoint is None or (shipped is not None and Path(self.checkpoint) == shipped.resolve()):
            return "the shipped checkpoint"
        return f"checkpoint {self.checkpoint}"


def choose_models(encoder: str, fusion: str, checkpoint: str | None = None) -> ModelChoice:
    """`auto` means the trained model where the checkpoint (``checkpoint``, else the shipped one) has it.
    A shipped checkpoint that is missing or does not load makes `auto` fall back on the oracle encoder and
    zero-shot fusion, with a warning; an explicit `learned` without one, a given ``checkpoint`` that does
    not load or one that no model of the run would use is an error (raised here, before any process
    starts)."""
    needs = encoder in ("auto", "learned") or fusion in ("auto", "learned")
    ckpt, warnings = {}, []
    if checkpoint is not None:
        if not needs:
            raise CheckpointError(f"--ckpt {checkpoint}: --encoder {encoder} and --fusion {fusion} use no checkpoint "
                                  "(the learned encoder and fusion do)")
        try:
            ckpt = read_checkpoint(checkpoint)
        except CheckpointError as exc:
            raise CheckpointError(f"--ckpt: {exc}") from None
    elif needs:
        try:
            ckpt = read_checkpoint(None)
        except CheckpointError as exc:
            if "learned" in (encoder, fusion):
                raise CheckpointError(f"--encoder/--fusion learned needs a trained checkpoint: {exc}") from None
            warnings.append(f"{exc}: `auto` runs the oracle encoder (LiDAR-fitted, not vision-only) and zero-shot "
                            "fusion instead")
    if encoder == "auto":
        encoder = "learned" if "encoder" in ckpt else "oracle"
    if fusion == "auto":
        fusion = "learned" if "fusion" in ckpt and encoder == "learned" else "zero-shot"
    if checkpoint is not None and fusion == "learned" and "fusion" not in ckpt:
        raise CheckpointError(f"--ckpt {checkpoint}: holds no fusion module (train it with `vogs-cp train --stage "
                              "collab --fusion learned`), or run --fusion zero-shot")
    anchors = int(ckpt["encoder_config"]["num_gaussians"]) if encoder == "learned" else None
    used = None
    if "learned" in (encoder, fusion):
        used = str((checkpoint_path(checkpoint) if checkpoint is not None else shipped_checkpoint()).resolve())
    return ModelChoice(encoder, fusion, anchors, tuple(warnings), used)


def resolve_models(encoder: str, fusion: str, checkpoint: str | None = None) -> tuple[str, str]:
    """(encoder, fusion) with `auto` resolved (``choose_models``)."""
    choice = choose_models(encoder, fusion, checkpoint)
    return choice.encoder, choice.fusion


FALLBACK_AUTO = "fast"  # what --fallback auto falls back on, with the learned encoder on the shipped default


def choose_fallback(fallback: str, *, clock: str, models: ModelChoice, checkpoint: str | None) -> str | None:
    """The checkpoint (absolute path) an agent encodes with while its own work misses its deadlines under the
    real-time clock (``--fallback``; agents/runtime/shedding.py), or None. None under the virtual clock (no
    deadlines: the run stays deterministic), without the learned encoder, and for `auto` with a ``checkpoint``
    other than the shipped default (nothing is known lighter than it); `auto` with the default is `fast`. A
    given one must hold the encoder (and the fusion where the run's is learned) and take the same images as the
    run's checkpoint; else an error, raised before any process starts."""
    if fallback == "none" or clock == VIRTUAL:
        return None
    if models.encoder != "learned":
        if fallback == "auto":
            return None
        raise CheckpointError(f"--fallback {fallback}: the run's encoder is {models.encoder}; a fallback checkpoint "
                              "is the learned encoder's")
    if fallback == "auto":
        if checkpoint is not None and checkpoint_path(checkpoint).resolve() != (shipped_checkpoint() or Path()).resolve():
            return None
        if FALLBACK_AUTO not in shipped_names():
            return None
        fallback = FALLBACK_AUTO
    try:
        ckpt, own = read_checkpoint(fallback), read_checkpoint(checkpoint)
    except CheckpointError as exc:
        raise CheckpointError(f"--fallback: {exc}") from None
    if "encoder" not in ckpt or (models.fusion == "learned" and "fusion" not in ckpt):
        raise CheckpointError(f"--fallback {fallback}: holds no {'encoder' if 'encoder' not in ckpt else 'fusion'} "
                              "module; the fallback replaces the run's learned models")
    size, own_size = (tuple(c["encoder_config"]["image_size"]) for c in (ckpt, own))
    if size != own_size:
        raise CheckpointError(f"--fallback {fallback}: its encoder takes {size[0]}x{size[1]} images, the run's "
                              f"{own_size[0]}x{own_size[1]}; a frame is read once, at one size")
    path = str(checkpoint_path(fallback).resolve())
    return None if path == models.checkpoint else path


def resolve_device(name: str) -> str:
    """auto -> cuda when available, else cpu; an explicit cuda without one is an error."""
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise VogsCpError(f"--device {name}: no CUDA device is available in this build")
    if name != "cpu" and not name.startswith("cuda"):
        raise VogsCpError(f"--device must be auto, cpu or cuda[:N], got {name!r}")
    return name
