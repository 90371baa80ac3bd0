"""Ground-truth semantic occupancy from semantic LiDAR: the ego's own and the collaborative one.

As docs/DESIGN.md ("Facts from the paper") has it, points inside the grid: each voxel takes the majority label of its points (ties go to the smaller
label). Collaborative GT: the points of every CAV within communication range of the ego (2-D distance
between LiDAR poses), moved into the ego's LiDAR frame, voxelised the same way. Two modes say what the
voxels without points are:

- ``surface`` (the default, the project's original protocol): all of them are 13 (empty), so space behind
  surfaces and inside objects counts as empty and label 0 (unknown) only comes from unknown CARLA tags;
- ``observed``: each contributing CAV's rays (its LiDAR origin to each of its semantic points, see
  scenarios/rays.py) make the voxels they cross before their hit 13 (empty); the voxels no ray
  reaches are 0 (unknown), which the metric masks, like Occ3D's visibility masks.

Results are cached in memory (LRU) and on disk under the user's cache (scenarios/cache.py, kind ``gt``,
``*.npz``), never beside the data, keyed by the mode and the grid and invalidated when a source file changes.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
import zipfile
from collections import OrderedDict
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from vogs_cp.scenarios.cache import FORMAT_VERSION, scenario_cache_dir
from vogs_cp.scenarios.classes import EMPTY_LABEL, NUM_LABELS, carla_tags_to_classes
from vogs_cp.scenarios.dataset import Scenario, clear_yaml_memory, load_lidar_pose
from vogs_cp.scenarios.errors import ScenarioError, split_error
from vogs_cp.scenarios.opv2v import COMM_RANGE_M, GT_MODES
from vogs_cp.scenarios.pcd import read_pcd
from vogs_cp.scenarios.rays import free_voxels, free_voxels_reference
from vogs_cp_core import VoxelGrid, relative_transform

log = logging.getLogger(__name__)

_MEMORY_CACHE_SIZE = 64
_memory: OrderedDict[tuple, np.ndarray] = OrderedDict()
DEFAULT_GRID = VoxelGrid()
UNKNOWN_LABEL = 0


def semantic_pcd_path(scenario: Scenario, cav_id: str, timestamp: str) -> Path:
    return scenario.cav_path(cav_id) / f"{timestamp}_semantic.pcd"


def load_semantic_points(scenario: Scenario, cav_id: str, timestamp: str) -> tuple[np.ndarray, np.ndarray]:
    """-> (xyz float32 [N, 3] in that CAV's LiDAR frame, project labels uint8 [N] in 0..12)."""
    scenario.frame_index(timestamp)
    path = semantic_pcd_path(scenario, cav_id, timestamp)
    if not path.is_file():
        raise ScenarioError(f"{path}: semantic point cloud is missing")
    cloud = read_pcd(path)
    if cloud.colors is None:
        raise ScenarioError(f"{path}: PCD has no colour field (rgb, rgba or r g b), so no CARLA tags")
    finite = np.isfinite(cloud.points).all(axis=1)
    if finite.all():  # the usual case: no copies
        return cloud.points, carla_tags_to_classes(cloud.colors[:, 2])
    return cloud.points[finite], carla_tags_to_classes(cloud.colors[finite, 2])


def _majority(points: np.ndarray | torch.Tensor, labels: np.ndarray | torch.Tensor, grid: VoxelGrid):
    """-> (majority label uint8 [V], has a point bool [V]) over the flattened grid; ties to the smaller label."""
    pts = np.asarray(points.numpy() if isinstance(points, torch.Tensor) else points, dtype=np.float64)
    lab = np.asarray(labels.numpy() if isinstance(labels, torch.Tensor) else labels).astype(np.int64)
    if pts.ndim != 2 or pts.shape[1] != 3 or lab.shape != (pts.shape[0],):
        raise ValueError(f"voxelize needs points [N, 3] and labels [N], got {list(pts.shape)} and {list(lab.shape)}")
    if lab.size and (lab.min() < 0 or lab.max() >= NUM_LABELS):
        raise ValueError(f"voxelize labels must lie in 0..{NUM_LABELS - 1}, got {lab.min()}..{lab.max()}")
    shape = np.array(grid.shape)
    idx = np.floor((pts - np.array(grid.range_min)) / np.array(grid.voxel_size)).astype(np.int64)  # [N, 3]
    inside = ((idx >= 0) & (idx < shape)).all(axis=1)
    idx, lab = idx[inside], lab[inside]
    flat = (idx[:, 0] * shape[1] + idx[:, 1]) * shape[2] + idx[:, 2]  # [M]
    n_vox = grid.num_voxels
    counts = np.bincount(flat * NUM_LABELS + lab, minlength=n_vox * NUM_LABELS).reshape(n_vox, NUM_LABELS)
    return counts.argmax(axis=1).astype(np.uint8), counts.sum(axis=1) > 0  # argmax: first maximum


def voxelize(points: np.ndarray | torch.Tensor, labels: np.ndarray | torch.Tensor, grid: VoxelGrid) -> np.ndarray:
    """points [N, 3], labels [N] in 0..13 -> uint8 [X, Y, Z]: majority label per voxel, 13 where no point."""
    out, occupied = _majority(points, labels, grid)
    out[~occupied] = EMPTY_LABEL
    return out.reshape(grid.shape)


def observed_voxelize(
    points: np.ndarray, labels: np.ndarray, origins: np.ndarray, origin_index: np.ndarray, grid: VoxelGrid,
    *, reference: bool = False,
) -> np.ndarray:
    """The observed-space labels uint8 [X, Y, Z]: hit voxels keep their majority label, voxels crossed by a ray
    (origins [K, 3], origin_index [N]: the origin of point n's ray) before its hit are 13, the rest 0.

    ``reference=True`` traverses the rays with the slow numpy oracle instead of the compiled DDA.
    """
    out, occupied = _majority(points, labels, grid)
    traverse = free_voxels_reference if reference else free_voxels
    free = traverse(origins, origin_index, np.asarray(points, dtype=np.float64), grid).reshape(-1)
    out[~occupied] = UNKNOWN_LABEL
    out[free & ~occupied] = EMPTY_LABEL
    return out.reshape(grid.shape)


def _pose_xy(scenario: Scenario, cav_id: str, timestamp: str) -> np.ndarray:
    return load_lidar_pose(scenario, cav_id, timestamp)[:2, 3].numpy()


OnFlaw = Callable[[Path, str], None]  # (the file, what is wrong with it): a CAV's input left out


def cavs_in_range(scenario: Scenario, ego_id: str, timestamp: str, range_m: float = COMM_RANGE_M, *,
                  on_flaw: OnFlaw | None = None) -> tuple[str, ...]:
    """The ego and every CAV at `timestamp` whose LiDAR is within `range_m` (2-D) of the ego's, in the
    scenario's id order. A CAV absent at `timestamp` takes no part; with ``on_flaw``, neither does one
    whose YAML cannot be read (``on_flaw`` is told; without it that is a ScenarioError)."""
    ego_xy = _pose_xy(scenario, ego_id, timestamp)
    out = []
    for cav in scenario.cavs_at(timestamp):
        if cav == ego_id:
            out.append(cav)
            continue
        try:
            xy = _pose_xy(scenario, cav, timestamp)
        except ScenarioError as exc:
            if on_flaw is None:
                raise
            on_flaw(scenario.cav_path(cav) / f"{timestamp}.yaml", split_error(exc)[1])
            continue
        if float(np.linalg.norm(xy - ego_xy)) <= range_m:
            out.append(cav)
    return tuple(out)


def pairwise_distances(scenario: Scenario, timestamp: str) -> dict[tuple[str, str], float]:
    """2-D distances (m) between the LiDAR poses of every pair of CAVs present at `timestamp`."""
    ids = scenario.cavs_at(timestamp)
    xy = {cav: _pose_xy(scenario, cav, timestamp) for cav in ids}
    return {(a, b): float(np.linalg.norm(xy[a] - xy[b])) for i, a in enumerate(ids) for b in ids[i + 1 :]}


def _signature(paths: Sequence[Path]) -> str:
    items = []
    for p in paths:
        try:
            st = p.stat()
        except OSError:
            what = "semantic point cloud" if p.suffix == ".pcd" else "YAML"
            raise ScenarioError(f"{p}: {what} is missing") from None
        items.append([p.name if p.parent.name == "" else f"{p.parent.name}/{p.name}", st.st_size, st.st_mtime_ns])
    return json.dumps([FORMAT_VERSION, items])


def _grid_key(grid: VoxelGrid, extra: str) -> str:
    text = json.dumps([grid.range_min, grid.range_max, grid.shape, extra])
    return hashlib.sha1(text.encode()).hexdigest()[:12]


def _cached(
    *, kind: str, scenario: Scenario, ego_id: str, timestamp: str, grid: VoxelGrid, extra: str,
    sources: Sequence[Path], compute: Callable[[], np.ndarray], keep: Callable[[], bool] = lambda: True,
) -> torch.Tensor:
    """The grid from memory, the disk cache or ``compute``; a computed grid is kept only if ``keep()``
    (a grid missing a flawed CAV's points is not: the next read must see the flaw again)."""
    signature = _signature(sources)
    key = (kind, str(scenario.path), ego_id, timestamp, grid, extra, signature)
    if key in _memory:
        _memory.move_to_end(key)
        return torch.from_numpy(_memory[key].copy())
    cache_file = scenario_cache_dir(scenario.path, "gt") / f"{ego_id}_{timestamp}_{kind}_{_grid_key(grid, extra)}.npz"
    labels = None
    if cache_file.is_file():
        try:
            with np.load(cache_file) as npz:
                if str(npz["signature"]) == signature and tuple(npz["labels"].shape) == grid.shape:
                    labels = npz["labels"].astype(np.uint8)
        except (OSError, ValueError, KeyError, zipfile.BadZipFile) as exc:
            log.warning("ignoring unreadable GT cache %s: %s", cache_file, exc)
    if labels is None:
        labels = compute()
        if not keep():
            return torch.from_numpy(labels)
        _write_cache(cache_file, labels, signature)
    _memory[key] = labels
    while len(_memory) > _MEMORY_CACHE_SIZE:
        _memory.popitem(last=False)
    return torch.from_numpy(labels.copy())


def _write_cache(path: Path, labels: np.ndarray, signature: str) -> None:
    """Atomic write (temp file + rename); an unwritable cache just goes uncached on disk."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=".npz")
        with os.fdopen(fd, "wb") as f:
            np.savez_compressed(f, labels=labels, signature=np.array(signature))
        os.replace(tmp, path)
    except OSError as exc:
        log.debug("cannot write GT cache %s: %s", path, exc)


def clear_memory_cache() -> None:
    """Forget the GT grids and YAMLs kept in this process (the disk caches stay)."""
    _memory.clear()
    clear_yaml_memory()


def _check_mode(mode: str) -> None:
    if mode not in GT_MODES:
        raise ValueError(f"GT mode must be one of {', '.join(GT_MODES)}, got {mode!r}")


def ego_gt(
    scenario: Scenario, ego_id: str, timestamp: str, grid: VoxelGrid = DEFAULT_GRID, *, mode: str = "surface"
) -> torch.Tensor:
    """The ego's own GT: torch uint8 [X, Y, Z] in its LiDAR frame (see the module docstring for `mode`).

    ``surface``: 1..13 (0 only where unknown points win); ``observed``: 0 where no ray of the ego reaches.
    """
    _check_mode(mode)
    pcd = semantic_pcd_path(scenario, ego_id, timestamp)

    def compute() -> np.ndarray:
        pts, lab = load_semantic_points(scenario, ego_id, timestamp)
        if mode == "surface":
            return voxelize(pts, lab, grid)
        return observed_voxelize(pts, lab, np.zeros((1, 3)), np.zeros(len(pts), dtype=np.int64), grid)

    return _cached(kind="ego" if mode == "surface" else "ego-observed", scenario=scenario, ego_id=ego_id,
                   timestamp=timestamp, grid=grid, extra="", sources=[pcd], compute=compute)


def _clouds_in_ego_frame(scenario: Scenario, ego_id: str, timestamp: str, cavs: Sequence[str],
                         on_flaw: OnFlaw | None = None):
    """Per CAV: (xyz [N, 3] f64 in the ego's LiDAR frame, labels [N], that CAV's LiDAR origin [3] there).
    With ``on_flaw``, another CAV whose semantic cloud cannot be read is told of and left out."""
    ego_pose = load_lidar_pose(scenario, ego_id, timestamp)
    for cav in cavs:
        try:
            pts, lab = load_semantic_points(scenario, cav, timestamp)
        except ScenarioError as exc:
            if on_flaw is None or cav == ego_id:
                raise
            on_flaw(semantic_pcd_path(scenario, cav, timestamp), split_error(exc)[1])
            continue
        pts = pts.astype(np.float64)
        origin = np.zeros(3)
        if cav != ego_id:  # the ego's own points stay bit-exact, so ego-occupied implies collab-occupied
            t = relative_transform(load_lidar_pose(scenario, cav, timestamp), ego_pose).numpy()
            pts = pts @ t[:3, :3].T + t[:3, 3]
            origin = t[:3, 3].copy()
        yield pts, lab, origin


def collaborative_points(
    scenario: Scenario, ego_id: str, timestamp: str, *, range_m: float = COMM_RANGE_M, on_flaw: OnFlaw | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Every in-range CAV's semantic points moved into the ego's LiDAR frame -> (xyz [N, 3] f64, labels [N])."""
    cavs = cavs_in_range(scenario, ego_id, timestamp, range_m, on_flaw=on_flaw)
    return _gathered(scenario, ego_id, timestamp, cavs, on_flaw)[:2]


def collaborative_rays(
    scenario: Scenario, ego_id: str, timestamp: str, *, range_m: float = COMM_RANGE_M, on_flaw: OnFlaw | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """`collaborative_points` plus where each point was seen from -> (xyz [N, 3], labels [N], origins [K, 3]
    (the in-range CAVs' LiDAR origins in the ego frame, in `cavs_in_range` order), origin_index [N])."""
    cavs = cavs_in_range(scenario, ego_id, timestamp, range_m, on_flaw=on_flaw)
    return _gathered(scenario, ego_id, timestamp, cavs, on_flaw)


def _gathered(scenario: Scenario, ego_id: str, timestamp: str, cavs: Sequence[str], on_flaw: OnFlaw | None):
    """The clouds of ``cavs`` in the ego frame, one array of each -> (xyz, labels, origins, origin_index)."""
    clouds = list(_clouds_in_ego_frame(scenario, ego_id, timestamp, cavs, on_flaw))
    origin_index = np.concatenate([np.full(len(c[0]), k, dtype=np.int64) for k, c in enumerate(clouds)])
    return (np.concatenate([c[0] for c in clouds]), np.concatenate([c[1] for c in clouds]),
            np.stack([c[2] for c in clouds]), origin_index)


def collaborative_gt(
    scenario: Scenario, ego_id: str, timestamp: str, grid: VoxelGrid = DEFAULT_GRID, *, range_m: float = COMM_RANGE_M,
    mode: str = "surface", on_flaw: OnFlaw | None = None,
) -> torch.Tensor:
    """Collaborative GT: torch uint8 [X, Y, Z], all in-range CAVs' points voxelised in the ego's frame.

    ``mode="observed"`` casts every in-range CAV's rays from its own LiDAR (module docstring). Another
    CAV's unreadable YAML or semantic cloud is a ScenarioError, or with ``on_flaw`` that CAV is left out
    of this frame's GT and ``on_flaw(file, reason)`` told (the ego's own are always errors).
    """
    _check_mode(mode)
    flaws: list[tuple[Path, str]] = []

    def flawed(path: Path, reason: str) -> None:
        flaws.append((path, reason))
        on_flaw(path, reason)

    told = None if on_flaw is None else flawed
    cavs = cavs_in_range(scenario, ego_id, timestamp, range_m, on_flaw=told)
    sources = [semantic_pcd_path(scenario, c, timestamp) for c in cavs]
    missing = [p for p in sources if told is not None and p.parent.name != ego_id and not p.is_file()]
    for path in missing:
        told(path, "semantic point cloud is missing")
    cavs = tuple(c for c in cavs if semantic_pcd_path(scenario, c, timestamp) not in missing)
    sources = [semantic_pcd_path(scenario, c, timestamp) for c in cavs]
    sources += [scenario.cav_path(c) / f"{timestamp}.yaml" for c in cavs]

    def compute() -> np.ndarray:
        xyz, labels, origins, origin_index = _gathered(scenario, ego_id, timestamp, cavs, told)
        if mode == "surface":
            return voxelize(xyz, labels, grid)
        return observed_voxelize(xyz, labels, origins, origin_index, grid)

    return _cached(kind="collab" if mode == "surface" else "collab-observed", scenario=scenario, ego_id=ego_id,
                   timestamp=timestamp, grid=grid, extra=f"{range_m:g}|{','.join(cavs)}", sources=sources,
                   compute=compute, keep=lambda: not flaws)
