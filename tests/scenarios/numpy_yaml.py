"""Rewrite a scenario's frame YAMLs the way OpenCDA / OpenCOOD dumped OPV2V, V2XSet and V2V4Real: numpy-typed.

`rewrite_numpy_tagged(folder)` parses every ``<cav>/<timestamp>.yaml`` under `folder` (a dataset root,
split or scenario) as plain YAML and dumps it again with PyYAML's full Dumper after turning its values
into numpy objects, so the files carry the published tags: ``lidar_pose``, ``intrinsic`` and
``extrinsic`` as ndarrays (``_reconstruct``), ``ego_speed``, ``cords`` and vehicle speeds as numpy float64
scalars, vehicle ``angle``/``center`` as tuples, plus a V2XSet-style ``plan_trajectory`` of scalars. Every
number keeps its exact float64 value, so a reader must give the same frames, poses and GT as before.

``numpy_module="numpy.core.multiarray"`` writes the module path of numpy 1.x dumps (the published
datasets); the default, ``None``, keeps what this numpy writes (``numpy._core.multiarray`` under numpy 2).

    .venv/bin/python tests/scenarios/numpy_yaml.py DATA_DIR [--numpy-module numpy.core.multiarray]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
import yaml

from vogs_cp.scenarios.yaml_loader import load_frame_yaml

ARRAY_KEYS = ("lidar_pose", "intrinsic", "extrinsic")
SCALAR_LIST_KEYS = ("cords", "true_ego_pos", "predicted_ego_pos")
TUPLE_KEYS = ("angle", "center")


def _dumped_module() -> str:
    """The module path this numpy's pickling names for scalars (what yaml.dump writes)."""
    text = yaml.dump(np.float64(1.0))
    return "numpy._core.multiarray" if "numpy._core.multiarray" in text else "numpy.core.multiarray"


def _numpy_typed(value, key: str | None = None):
    if isinstance(value, dict):
        return {k: _numpy_typed(v, str(k)) for k, v in value.items()}
    if isinstance(value, list):
        if key in ARRAY_KEYS:
            return np.asarray(value, dtype=np.float64)
        if key in SCALAR_LIST_KEYS:
            return [np.float64(v) for v in value]
        if key in TUPLE_KEYS:
            return tuple(float(v) for v in value)
        return [_numpy_typed(v) for v in value]
    if isinstance(value, bool):
        return value
    if isinstance(value, float):
        return np.float64(value)
    if isinstance(value, int):
        return np.int64(value)
    return value


def numpy_tagged_text(plain: dict, *, numpy_module: str | None = None) -> str:
    """The YAML text PyYAML's full Dumper writes for `plain` with numpy values (see the module docstring)."""
    data = _numpy_typed(plain)
    pose = data.get("lidar_pose")
    if isinstance(pose, np.ndarray) and pose.shape == (6,):
        data["plan_trajectory"] = [[np.float64(pose[0] + k), np.float64(pose[1]), np.float64(8.3)] for k in range(3)]
    text = yaml.dump(data, Dumper=yaml.Dumper, default_flow_style=False)
    if numpy_module is not None:
        text = text.replace(_dumped_module(), numpy_module)
    return text


def frame_yamls(folder: Path) -> list[Path]:
    """Every ``<cav>/<timestamp>.yaml`` under `folder` (numeric CAV and timestamp names, no cache folders)."""
    out = []
    for path in sorted(Path(folder).rglob("*.yaml")):
        if path.stem.lstrip("-").isdigit() and path.parent.name.lstrip("-").isdigit():
            out.append(path)
    return out


def rewrite_numpy_tagged(folder: str | Path, *, numpy_module: str | None = None, first: int | None = None) -> int:
    """Rewrite every frame YAML under `folder` in numpy-tagged form, in place (``first``: only each CAV's first
    that many frames); -> how many files.

    The new files get a modification time 1 s later than the old, so readers' caches keyed by size and
    mtime parse them again.
    """
    paths = frame_yamls(Path(folder))
    if first is not None:
        by_cav: dict[Path, list[Path]] = {}
        for path in paths:
            by_cav.setdefault(path.parent, []).append(path)
        paths = [p for cav in by_cav.values() for p in sorted(cav, key=lambda p: int(p.stem))[:first]]
    for path in paths:
        plain = load_frame_yaml(path.read_text())
        before = path.stat().st_mtime_ns
        path.write_text(numpy_tagged_text(plain, numpy_module=numpy_module))
        later = max(before + 1_000_000_000, path.stat().st_mtime_ns)
        os.utime(path, ns=(later, later))
    return len(paths)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", type=Path)
    parser.add_argument("--numpy-module", default=None, help="e.g. numpy.core.multiarray (numpy 1.x dumps)")
    args = parser.parse_args()
    print(f"rewrote {rewrite_numpy_tagged(args.folder, numpy_module=args.numpy_module)} frame YAMLs")
