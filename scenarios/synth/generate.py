"""`generate_town`: write synthetic towns in the OPV2V / Semantic-OPV2V on-disk layout.

Per scenario: a procedural town (`town.py`), 1-7 CAVs driving at 10 Hz, and per CAV and frame the YAML
of the real format, four camera PNGs rendered with OPV2V's rig, ``<timestamp>.pcd`` (x y z intensity)
and ``<timestamp>_semantic.pcd`` (x y z rgb, CARLA tag in the blue byte), all from one ray caster.
Deterministic: every byte depends only on the arguments (not on the workers, nor on the sensor backend:
the compiled one and the numpy reference write the same files).
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import time
from collections.abc import Iterator, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from PIL import Image
from tqdm import tqdm

from vogs_cp.scenarios.cameras import rigid_inverse
from vogs_cp.scenarios.dataset import CAMERA_NAMES
from vogs_cp.scenarios.errors import ScenarioError
from vogs_cp.scenarios.pcd import pack_rgb_float, write_pcd
from vogs_cp.scenarios.synth.render import (
    BACKENDS,
    CAMERA_FOV_DEG,
    CAMERA_MOUNTS,
    LIDAR_HEIGHT_M,
    LidarSpec,
    cast_camera,
    cast_lidar,
    intrinsic_for,
    lidar_returns,
    shade_camera,
    warm_up,
    yaw_pose,
)
from vogs_cp.scenarios.synth.spec import DEFAULT_IMAGE_SIZE, GENERATOR_VERSION, SPLIT_CODES
from vogs_cp.scenarios.synth.town import Town, Track, build_town

log = logging.getLogger(__name__)

DEFAULT_SPLITS: Mapping[str, int] = {"train": 1, "validate": 1, "test": 1}
MAX_CAVS = 7
MAX_FRAME_STEP = 50
DEFAULT_LIDAR = LidarSpec()
FIRST_TIMESTAMP = 68  # OPV2V's recordings start a little after spawn and step by 2 (20 Hz sim, 10 Hz saved)
VEHICLE_LIST_RANGE_M = 120.0


@dataclass
class StageClock:
    """CPU and wall seconds per stage of generation, summed over every call (bench/generate.py's profile).
    Stages: "town build" (once per scenario), "numba warm-up", then per frame "frame" (all of it) and
    within it "frame boxes", "camera ray cast", "camera shading", "PNG encoding", "LiDAR ray cast",
    "semantic LiDAR", "PCD writing" and "YAML". CPU seconds are the whole process's, so threads that a
    library runs beside a stage count too."""

    cpu_s: dict[str, float] = field(default_factory=dict)
    wall_s: dict[str, float] = field(default_factory=dict)
    calls: dict[str, int] = field(default_factory=dict)

    @contextlib.contextmanager
    def stage(self, name: str) -> Iterator[None]:
        cpu0, wall0 = time.process_time(), time.perf_counter()
        try:
            yield
        finally:
            self.cpu_s[name] = self.cpu_s.get(name, 0.0) + time.process_time() - cpu0
            self.wall_s[name] = self.wall_s.get(name, 0.0) + time.perf_counter() - wall0
            self.calls[name] = self.calls.get(name, 0) + 1


def _stage(clock: StageClock | None, name: str) -> contextlib.AbstractContextManager:
    return contextlib.nullcontext() if clock is None else clock.stage(name)


def _split_code(split: str) -> int:
    return SPLIT_CODES.get(split, 3 + sum(ord(c) for c in split))


def scenario_name(seed: int, split: str, index: int) -> str:
    return f"town_s{seed}_{split}_{index:02d}"


def timestamp_name(frame: int) -> str:
    return f"{FIRST_TIMESTAMP + 2 * frame:06d}"


def _cav_ids(seed_words: tuple[int, ...], n_cavs: int) -> list[str]:
    rng = np.random.default_rng([*seed_words, 99])
    return [str(v) for v in sorted(rng.choice(np.arange(100, 2000), size=n_cavs, replace=False).tolist())]


def _pose6(m: np.ndarray) -> list[float]:
    """[4, 4] with roll = pitch = 0 -> OPV2V [x, y, z, roll, yaw, pitch]."""
    yaw = float(np.degrees(np.arctan2(m[1, 0], m[0, 0])))
    return [float(m[0, 3]), float(m[1, 3]), float(m[2, 3]), 0.0, yaw, 0.0]


def _vehicle_entry(tr: Track, frame: int) -> dict:
    half_l, half_w, half_h = tr.extent
    x, y = tr.xy[frame]
    return {
        "angle": [0.0, float(tr.yaw_deg[frame]), 0.0],
        "center": [0.0, 0.0, float(half_h)],
        "extent": [float(half_l), float(half_w), float(half_h)],
        "location": [float(x), float(y), 0.0],
        "speed": float(tr.speed_kmh[frame]),
    }


def _write_cav_frame(town: Town, *, cav: Track, frame: int, folder: Path, image_size: tuple[int, int],
                     lidar: LidarSpec, boxes, noise_rng: np.random.Generator, backend: str,
                     clock: StageClock | None) -> None:
    with _stage(clock, "frame boxes"):
        own = boxes.select(boxes.obj != cav.index)
    x, y = cav.xy[frame]
    yaw = float(cav.yaw_deg[frame])
    vehicle_to_world = yaw_pose(float(x), float(y), 0.0, yaw)
    lidar_to_world = vehicle_to_world @ yaw_pose(0.0, 0.0, LIDAR_HEIGHT_M, 0.0)
    stamp = timestamp_name(frame)
    intrinsic = intrinsic_for(*image_size)
    data: dict = {}
    for name, mount in zip(CAMERA_NAMES, CAMERA_MOUNTS):
        cam_to_world = vehicle_to_world @ yaw_pose(mount[0], mount[1], mount[2], mount[4])
        with _stage(clock, "camera ray cast"):
            hits = cast_camera(own, cam_to_world=cam_to_world, intrinsic=intrinsic, size=image_size, backend=backend)
        with _stage(clock, "camera shading"):
            image = shade_camera(town, own, hits, rng=noise_rng, backend=backend)
        with _stage(clock, "PNG encoding"):
            Image.fromarray(image).save(folder / f"{stamp}_{name}.png", compress_level=1)
        data[name] = {
            "cords": _pose6(cam_to_world),
            "extrinsic": (rigid_inverse(cam_to_world) @ lidar_to_world).tolist(),  # LiDAR to camera, as OpenCDA
            "intrinsic": intrinsic.tolist(),
        }
    with _stage(clock, "LiDAR ray cast"):
        scan = cast_lidar(own, lidar_to_world=lidar_to_world, spec=lidar, backend=backend)
    with _stage(clock, "semantic LiDAR"):
        xyz, tag, intensity = lidar_returns(town, own, scan, backend=backend)
    with _stage(clock, "PCD writing"):
        rgb = np.zeros((len(tag), 3), np.uint8)
        rgb[:, 2] = tag
        write_pcd(folder / f"{stamp}_semantic.pcd", {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2],
                                                     "rgb": pack_rgb_float(rgb)})
        write_pcd(folder / f"{stamp}.pcd", {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "intensity": intensity})
    here = np.array([x, y])
    vehicles = {
        int(tr.vehicle_id): _vehicle_entry(tr, frame)
        for tr in town.tracks
        if tr is not cav and float(np.linalg.norm(tr.xy[frame] - here)) <= VEHICLE_LIST_RANGE_M
    }
    pose = _pose6(vehicle_to_world)
    head = {
        "lidar_pose": _pose6(lidar_to_world),
        "true_ego_pos": pose,
        "predicted_ego_pos": pose,
        "ego_speed": float(cav.speed_kmh[frame]),
    }
    doc = {**head, **data, "vehicles": vehicles}
    with _stage(clock, "YAML"):
        (folder / f"{stamp}.yaml").write_text(yaml.dump(doc, Dumper=yaml.CSafeDumper, default_flow_style=None,
                                                        sort_keys=False))


def _protocol(*, seed: int, split: str, index: int, n_cavs: int, n_frames: int, frame_step: int, image_size,
              lidar: LidarSpec, has_bridge: bool) -> dict:
    return {
        "description": "vogs-cp synthetic town in the OPV2V layout",
        "generator": {"name": "vogs-cp", "version": GENERATOR_VERSION, "seed": seed, "split": split, "index": index},
        "world": {"fixed_delta_seconds": 0.1, "town": "synthetic", "bridge": has_bridge},
        "scenario": {"cavs": n_cavs, "frames": n_frames, "frame_step": frame_step},
        "sensor": {
            "camera": {"fov": CAMERA_FOV_DEG, "image_size_x": image_size[0], "image_size_y": image_size[1],
                       "positions": [list(m) for m in CAMERA_MOUNTS]},
            "lidar": {"channels": lidar.channels, "range": lidar.max_range_m, "upper_fov": lidar.upper_fov_deg,
                      "lower_fov": lidar.lower_fov_deg, "points_per_rotation": lidar.channels * lidar.n_azimuth,
                      "height": LIDAR_HEIGHT_M},
        },
    }


def _cav_range(n_cavs: int | tuple[int, int]) -> tuple[int, int]:
    """(low, high) of `n_cavs`: one count, or a range (low, high) with low <= high."""
    if isinstance(n_cavs, int):
        return n_cavs, n_cavs
    low, high = (int(v) for v in n_cavs)
    if low > high:
        raise ScenarioError(f"generate: --cavs {low}-{high}: the range must run from low to high")
    return low, high


def cavs_of_scenario(n_cavs: int | tuple[int, int], index: int) -> int:
    """The CAVs of scenario `index` of a split: `n_cavs`, or low + index mod (high - low + 1) of a range."""
    low, high = _cav_range(n_cavs)
    return low + index % (high - low + 1)


def _check(*, n_cavs: int, n_frames: int, frame_step: int, splits: Mapping[str, int], image_size) -> None:
    if not 1 <= n_cavs <= MAX_CAVS:
        raise ScenarioError(f"generate: --cavs must be 1..{MAX_CAVS}, got {n_cavs}")
    if n_frames < 1:
        raise ScenarioError(f"generate: --frames must be at least 1, got {n_frames}")
    if not 1 <= frame_step <= MAX_FRAME_STEP:
        raise ScenarioError(f"generate: --frame-step must be 1..{MAX_FRAME_STEP}, got {frame_step}")
    if not splits or any(int(v) < 0 for v in splits.values()) or sum(splits.values()) < 1:
        raise ScenarioError(f"generate: scenarios per split must be non-negative and not all zero, got {dict(splits)}")
    w, h = image_size
    if w < 16 or h < 12 or w % 2 or h % 2:
        raise ScenarioError(f"generate: image size {w}x{h} must be even and at least 16x12")


_WORKER_STATE: dict = {}


def _init_worker(state: dict) -> None:
    _WORKER_STATE.update(state)


def _render_frame(frame: int, state: dict | None = None) -> int:
    """Write every CAV of one frame (in a worker process, or inline with `state`); -> CAV-frames written."""
    st = _WORKER_STATE if state is None else state
    town: Town = st["town"]
    clock = st.get("clock")
    with _stage(clock, "frame"):
        with _stage(clock, "frame boxes"):
            boxes = town.boxes(frame)
        cavs = [tr for tr in town.tracks if tr.is_cav]
        for k, cav in enumerate(cavs):
            noise_rng = np.random.default_rng([*st["seed_words"], k, frame, 1])
            _write_cav_frame(town, cav=cav, frame=frame, folder=st["folder"] / cav.vehicle_id,
                             image_size=st["image_size"], lidar=st["lidar"], boxes=boxes, noise_rng=noise_rng,
                             backend=st["backend"], clock=clock)
    return len(cavs)


def _scenario_state(out: Path, *, seed: int, split: str, index: int, n_cavs: int, n_frames: int, frame_step: int,
                    image_size: tuple[int, int], lidar: LidarSpec, backend: str,
                    clock: StageClock | None = None) -> dict:
    """Build scenario `index` of `split`, create its folders and write its data_protocol.yaml; -> the
    state that `_render_frame` needs."""
    seed_words = (int(seed), _split_code(split), index)
    has_bridge = index % 2 == 0
    with _stage(clock, "town build"):
        town = build_town(seed_words, n_cavs=n_cavs, n_frames=(n_frames - 1) * frame_step + 1, has_bridge=has_bridge,
                          cav_ids=_cav_ids(seed_words, n_cavs))
    folder = out / split / scenario_name(seed, split, index)
    for cav in (tr for tr in town.tracks if tr.is_cav):
        (folder / cav.vehicle_id).mkdir(parents=True, exist_ok=True)
    protocol = _protocol(seed=seed, split=split, index=index, n_cavs=n_cavs, n_frames=n_frames,
                         frame_step=frame_step, image_size=image_size, lidar=lidar, has_bridge=has_bridge)
    with _stage(clock, "YAML"):
        (folder / "data_protocol.yaml").write_text(yaml.dump(protocol, Dumper=yaml.CSafeDumper, sort_keys=False))
    if backend == "numba":
        with _stage(clock, "numba warm-up"):
            warm_up(town, size=image_size, spec=lidar)  # compile once here, not once per forked worker
    return {"town": town, "seed_words": seed_words, "folder": folder, "image_size": image_size, "lidar": lidar,
            "backend": backend, "clock": clock}


def write_frames(out_dir: str | Path, *, seed: int, frames: Sequence[int], n_cavs: int = 3, n_frames: int = 20,
                 split: str = "test", index: int = 0, image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE,
                 lidar: LidarSpec = DEFAULT_LIDAR, backend: str = "numba", clock: StageClock | None = None) -> Path:
    """Write only `frames` of one `n_frames`-long scenario, in this process, byte for byte as
    `generate_town(..., n_frames=n_frames)` writes those frames (frame_step 1); -> the scenario folder.
    For benchmarks and spot checks of long scenarios; `clock` times every stage."""
    image_size = (int(image_size[0]), int(image_size[1]))
    _check(n_cavs=n_cavs, n_frames=n_frames, frame_step=1, splits={split: 1}, image_size=image_size)
    if backend not in BACKENDS:
        raise ScenarioError(f"generate: backend must be one of {BACKENDS}, got {backend!r}")
    if any(not 0 <= f < n_frames for f in frames):
        raise ScenarioError(f"generate: frames must lie in 0..{n_frames - 1}, got {list(frames)}")
    state = _scenario_state(Path(out_dir), seed=seed, split=split, index=index, n_cavs=n_cavs, n_frames=n_frames,
                            frame_step=1, image_size=image_size, lidar=lidar, backend=backend, clock=clock)
    for frame in frames:
        _render_frame(int(frame), state)
    return state["folder"]


def default_workers() -> int:
    """Worker processes for generation: the CPUs this process may use, at most 4."""
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:
        n = os.cpu_count() or 1
    return max(1, min(4, n))


def generate_town(
    out_dir: str | Path,
    *,
    seed: int,
    n_cavs: int | tuple[int, int] = 3,
    n_frames: int = 20,
    frame_step: int = 1,
    splits: Mapping[str, int] = DEFAULT_SPLITS,
    image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE,
    progress: bool = True,
    lidar: LidarSpec = DEFAULT_LIDAR,
    workers: int | None = None,
    backend: str = "numba",
) -> list[Path]:
    """Write ``out_dir/<split>/<scenario>/...`` for `splits` {split: number of scenarios}; -> scenario folders.

    Even-indexed scenarios of each split have an overpass (bridge). The lowest CAV id is the ego.
    `n_cavs` is the CAVs of every scenario, or a range (low, high): scenario i of each split has
    ``cavs_of_scenario(n_cavs, i)`` of them, low + i mod (high - low + 1), so high - low + 1 scenarios
    of a split hold every count once.
    `frame_step` > 1 writes every frame_step-th frame of a drive (frame_step * 0.1 s apart), so that a
    few frames per scenario span the whole approach to the intersection, where the CAVs close in on each
    other, rather than its first half second; frame k keeps its timestamp on the 10 Hz clock either way.
    Frames are rendered by `workers` processes (default: `default_workers()`); the output does not
    depend on how many. `backend` picks the sensors' code: "numba" (compiled) or "numpy" (the slower
    reference); the output does not depend on it either.
    """
    image_size = (int(image_size[0]), int(image_size[1]))
    for count in _cav_range(n_cavs):
        _check(n_cavs=count, n_frames=n_frames, frame_step=frame_step, splits=splits, image_size=image_size)
    if backend not in BACKENDS:
        raise ScenarioError(f"generate: backend must be one of {BACKENDS}, got {backend!r}")
    frames = list(range(0, n_frames * frame_step, frame_step))  # simulated 10 Hz frames written
    workers = default_workers() if workers is None else max(1, int(workers))
    out = Path(out_dir)
    jobs = [(split, i) for split, count in splits.items() for i in range(int(count))]
    written = []
    total = sum(cavs_of_scenario(n_cavs, index) for _, index in jobs) * n_frames
    with tqdm(total=total, disable=not progress, desc="generate", unit="cav-frame") as bar:
        for split, index in jobs:
            cavs = cavs_of_scenario(n_cavs, index)
            state = _scenario_state(out, seed=seed, split=split, index=index, n_cavs=cavs, n_frames=n_frames,
                                    frame_step=frame_step, image_size=image_size, lidar=lidar, backend=backend)
            folder = state["folder"]
            if workers == 1 or n_frames == 1:
                for frame in frames:
                    bar.update(_render_frame(frame, state))
            else:
                ctx = multiprocessing.get_context("fork")
                with ProcessPoolExecutor(max_workers=min(workers, n_frames), mp_context=ctx,
                                         initializer=_init_worker, initargs=(state,)) as pool:
                    for done in pool.map(_render_frame, frames):
                        bar.update(done)
            log.info("wrote %s (%d CAVs, %d frames)", folder, cavs, n_frames)
            written.append(folder)
    return written
