"""The embedded default scenario: generated on first use into the user's cache, reused afterwards."""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

from vogs_cp.scenarios.cache import cache_root
from vogs_cp.scenarios.errors import ScenarioError
from vogs_cp.scenarios.synth.spec import DEFAULT_IMAGE_SIZE, GENERATOR_VERSION

log = logging.getLogger(__name__)

DEFAULT_SEED = 7
DEFAULT_CAVS = 3
DEFAULT_FRAMES = 20
STAMP_FILE = "vogs_default.json"


def generate_town(*args, **kwargs):
    """scenarios.generate.generate_town, imported when a scenario is generated: it loads the renderer
    and numba, which finding an existing default scenario (every run's launcher) needs neither of."""
    from vogs_cp.scenarios.synth.generate import generate_town as generate

    return generate(*args, **kwargs)


def _stamp() -> dict:
    return {"generator_version": GENERATOR_VERSION, "seed": DEFAULT_SEED, "cavs": DEFAULT_CAVS,
            "frames": DEFAULT_FRAMES, "image_size": list(DEFAULT_IMAGE_SIZE), "splits": {"test": 1}}


def _is_complete(folder: Path, stamp: dict) -> bool:
    try:
        return json.loads((folder / STAMP_FILE).read_text()) == stamp
    except (OSError, ValueError):
        return False


def default_scenario(*, cache_dir: str | Path | None = None, progress: bool = True,
                     on_generate: Callable[[Path], None] | None = None) -> Path:
    """The dataset root of the default scenario (3 CAVs, 20 frames, one `test` scenario), generated once
    (``generated_once``); a changed generator version or seed gives a new folder name, hence a fresh generation."""
    return generated_once(f"default-v{GENERATOR_VERSION}-seed{DEFAULT_SEED}", _stamp(), cache_dir=cache_dir,
                          what="the default scenario", on_generate=on_generate,
                          generate=lambda tmp: generate_town(tmp, seed=DEFAULT_SEED, n_cavs=DEFAULT_CAVS,
                                                             n_frames=DEFAULT_FRAMES, splits={"test": 1},
                                                             image_size=DEFAULT_IMAGE_SIZE, progress=progress))


def cached_town(name: str, *, seed: int, n_cavs: int | tuple[int, int], n_frames: int, frame_step: int = 1,
                splits: dict[str, int], image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE,
                cache_dir: str | Path | None = None, progress: bool = True) -> Path:
    """The dataset root of a generated town kept in the user's cache as ``<name>-v<generator version>``
    (``generated_once``): `generate_town`'s arguments, written once and found again by the same ones."""
    cavs = n_cavs if isinstance(n_cavs, int) else [int(v) for v in n_cavs]
    stamp = {"generator_version": GENERATOR_VERSION, "seed": int(seed), "cavs": cavs, "frames": int(n_frames),
             "frame_step": int(frame_step), "image_size": [int(v) for v in image_size],
             "splits": {k: int(v) for k, v in splits.items()}}
    return generated_once(f"{name}-v{GENERATOR_VERSION}", stamp, cache_dir=cache_dir, what=name,
                          generate=lambda tmp: generate_town(tmp, seed=seed, n_cavs=n_cavs, n_frames=n_frames,
                                                             frame_step=frame_step, splits=splits,
                                                             image_size=image_size, progress=progress))


def generated_once(folder: str, stamp: dict, *, generate: Callable[[Path], object], what: str,
                   cache_dir: str | Path | None = None, on_generate: Callable[[Path], None] | None = None) -> Path:
    """``<cache>/<folder>``, written by ``generate(tmp)`` unless a complete one (its stamp equal to `stamp`)
    is there already.

    Generated into a temporary folder beside the target and renamed into place, so two processes that
    call this at once both end with the same complete folder.
    """
    parent = Path(cache_dir) if cache_dir is not None else cache_root()
    target = parent / folder
    if _is_complete(target, stamp):
        return target
    try:
        parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=parent, prefix=f".{folder}-tmp-"))
    except OSError as exc:
        raise ScenarioError(f"{parent}: cannot create the cache folder of {what} ({exc})") from None
    try:
        log.info("generating %s into %s (first use)", what, target)
        if on_generate is not None:
            on_generate(target)
        generate(tmp)
        (tmp / STAMP_FILE).write_text(json.dumps(stamp))
        if target.exists() and not _is_complete(target, stamp):
            shutil.rmtree(target, ignore_errors=True)  # a stale or broken earlier attempt
        try:
            os.rename(tmp, target)
        except OSError:
            if not _is_complete(target, stamp):  # lost the race to a process whose result is broken
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    if not _is_complete(target, stamp):
        raise ScenarioError(f"{target}: {what} is incomplete after generation")
    return target
