"""The OPV2V / Semantic-OPV2V on-disk layout: splits, scenarios, CAVs, timestamps and per-frame records.

Layout: ``<root>/<split>/<scenario>/<cav_id>/<timestamp>.yaml`` with ``<timestamp>_camera0..3.png``,
``<timestamp>.pcd`` and (Semantic-OPV2V) ``<timestamp>_semantic.pcd``. Opening a dataset only lists
folders; YAML and images are read per frame by `load_frame`.
"""

from __future__ import annotations

import functools
import logging
import math
import os
import re
import stat
import tempfile
import threading
from collections import Counter, OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np
import torch
import yaml
from PIL import Image, UnidentifiedImageError

from vogs_cp.scenarios import cameras
from vogs_cp.scenarios.cache import FORMAT_VERSION, scenario_cache_dir
from vogs_cp.scenarios.errors import ScenarioError
from vogs_cp.scenarios.opv2v import CAMERA_NAMES, FRAME_PERIOD_NS  # noqa: F401 - re-exported
from vogs_cp.scenarios.yaml_loader import TagRefused, load_frame_yaml
from vogs_cp_core import pose_to_matrix

log = logging.getLogger(__name__)




_INT_NAME = re.compile(r"-?[0-9]+")


def _is_int(name: str) -> bool:
    """A CAV folder or timestamp name: an optionally negative decimal (not `int()`, which takes "1_2")."""
    return _INT_NAME.fullmatch(name) is not None


@dataclass(frozen=True)
class Scenario:
    """One recorded scenario: its CAV folders (sorted numerically), the ego's timestamps (the frames a run
    replays) with their capture times, and which CAV has which of them.

    A CAV missing at a timestamp takes no part in that frame (`has`); the capture times follow the ids'
    spacing (`capture_times_ns`), so a gap in the recording is replayed as the time it spans.
    """

    name: str
    split: str
    path: Path
    cav_ids: tuple[str, ...]
    ego_id: str
    timestamps: tuple[str, ...]
    capture_ns: tuple[int, ...] = ()  # per timestamp, from the first; () for frame index * 100 ms
    present: Mapping[str, frozenset[str]] = field(default_factory=dict, compare=False, hash=False)
    flaws: tuple[tuple[str, str], ...] = field(default=(), compare=False)  # (file or folder, what is wrong)

    @property
    def id(self) -> str:
        return f"{self.split}/{self.name}" if self.split else self.name

    def cav_path(self, cav_id: str) -> Path:
        if cav_id not in self.cav_ids:
            raise ScenarioError(f"{self.path}: no CAV {cav_id!r} (CAVs: {', '.join(self.cav_ids)})")
        return self.path / cav_id

    def frame_index(self, timestamp: str) -> int:
        try:
            return self.timestamps.index(timestamp)
        except ValueError:
            raise ScenarioError(
                f"{self.path}: no timestamp {timestamp!r} (has {self.timestamps[0]}..{self.timestamps[-1]})"
            ) from None

    def has(self, cav_id: str, timestamp: str) -> bool:
        """Whether CAV ``cav_id`` has a frame YAML at ``timestamp`` (listed when the scenario was opened)."""
        stamps = self.present.get(cav_id)
        return timestamp in self.timestamps if stamps is None else timestamp in stamps

    def cavs_at(self, timestamp: str) -> tuple[str, ...]:
        """The CAVs that take part in the frame at ``timestamp``."""
        return tuple(c for c in self.cav_ids if self.has(c, timestamp))

    def t_capture_ns(self, index: int) -> int:
        """Capture time of frame ``index`` since the scenario's first frame."""
        return self.capture_ns[index] if self.capture_ns else index * FRAME_PERIOD_NS


def _timestamps_of(cav_dir: Path) -> tuple[str, ...]:
    names = [p.stem for p in cav_dir.glob("*.yaml") if _is_int(p.stem)]
    return tuple(sorted(names, key=int))


def capture_times_ns(timestamps: tuple[str, ...]) -> tuple[tuple[int, ...], int, list[tuple[str, str]]]:
    """-> (capture time of each timestamp since the first, the id step of one frame, the gaps as (before,
    after) pairs).

    OPV2V's ids are CARLA frame numbers: OpenCDA's data dumper saves every second tick of a 0.05 s
    world, so ids step by 2 at the dataset's 10 Hz (Adver-City's counter steps by 1), and OpenCOOD's
    loaders take each listed frame as 100 ms ("the data is 10 hz for both opv2v and v2x-set"). Here the
    most common step between consecutive ids (the shorter of a tie) is one 100 ms period and every difference
    counts in those periods (rounded to a whole one): 68, 72, 74 with step 2 are 0, 200 and 300 ms.
    """
    ids = [int(t) for t in timestamps]
    steps = [b - a for a, b in zip(ids, ids[1:])]
    if not steps:
        return tuple(0 for _ in ids), 1, []
    counts = Counter(steps)
    step = min(d for d, n in counts.items() if n == max(counts.values()))  # a tie: the shorter step
    times = [0]
    for d in steps:
        times.append(times[-1] + max(1, round(d / step)) * FRAME_PERIOD_NS)
    gaps = [(timestamps[k], timestamps[k + 1]) for k, d in enumerate(steps) if d != step]
    return tuple(times), step, gaps


def read_scenario(path: Path, *, split: str = "") -> Scenario:
    """List one scenario folder; ScenarioError when no CAV folder holds a frame YAML.

    The ego is the lowest non-negative CAV id with frames (else the lowest id); its timestamps are the
    scenario's frames. A CAV that lacks some of them takes no part in those frames, one that has none at
    all in any (it is left out of ``cav_ids``); both are logged once, as is a gap in the timestamps.
    """
    path = Path(path)
    if not path.is_dir():
        raise ScenarioError(f"{path}: scenario folder does not exist")
    try:
        folders = tuple(sorted((p.name for p in path.iterdir() if p.is_dir() and _is_int(p.name)), key=int))
    except OSError as exc:
        raise ScenarioError(f"{path}: scenario folder cannot be read ({exc.strerror or exc})") from None
    if not folders:
        raise ScenarioError(f"{path}: scenario folder holds no CAV folders (numeric names)")
    per_cav = {cav: _timestamps_of(path / cav) for cav in folders}
    flaws: list[tuple[str, str]] = []
    for cav, stamps in per_cav.items():
        if not stamps:
            jsons = [p for p in (path / cav).glob("*.json") if _is_int(p.stem)]
            also = f"; it has {len(jsons)} <timestamp>.json files, which are not read" if jsons else ""
            why = (f"CAV folder holds no <timestamp>.yaml files (expected OPV2V's <timestamp>.yaml per frame, "
                   f"e.g. 000068.yaml{also})")
            if not any(per_cav.values()):
                raise ScenarioError(f"{path / cav}: {why}")
            flaws.append((str(path / cav), f"{why}; this CAV takes no part in the scenario"))
    cav_ids = tuple(c for c in folders if per_cav[c])
    non_negative = [c for c in cav_ids if int(c) >= 0]
    ego = non_negative[0] if non_negative else cav_ids[0]
    timestamps = per_cav[ego]
    for cav in cav_ids:
        missing = sorted(set(timestamps) - set(per_cav[cav]), key=int)
        if missing:
            flaws.append((str(path), f"CAV {cav} has no frame at {len(missing)} of the ego's {len(timestamps)} "
                                     f"timestamps ({', '.join(missing[:3])}{', ...' if len(missing) > 3 else ''}); "
                                     "it takes no part in those frames"))
    capture, step, gaps = capture_times_ns(timestamps)
    if gaps:
        before, after = gaps[0]
        flaws.append((str(path), f"{len(gaps)} gap(s) in the timestamps (one frame is {step} ids, 100 ms; first: "
                                 f"{before} to {after}); each is replayed as the time it spans"))
    for where, why in flaws:
        log.warning("%s: %s", where, why)
    present = {cav: frozenset(per_cav[cav]) for cav in cav_ids}
    return Scenario(name=path.name, split=split, path=path, cav_ids=cav_ids, ego_id=ego, timestamps=timestamps,
                    capture_ns=capture, present=present, flaws=tuple(flaws))


def _is_scenario_dir(path: Path) -> bool:
    return any(p.is_dir() and _is_int(p.name) for p in path.iterdir())


@dataclass(frozen=True)
class Dataset:
    """An OPV2V-style dataset root and the scenarios found under it (splits sorted by name); a scenario
    that cannot be listed is kept apart in ``broken`` (its id -> the error) and does not stop the others."""

    root: Path
    scenarios: list[Scenario]
    broken: Mapping[str, str] = field(default_factory=dict)

    @property
    def splits(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(s.split for s in self.scenarios))

    def scenario(self, name: str, split: str | None = None) -> Scenario:
        """The scenario called `name` (or `split/name`); ScenarioError when absent, ambiguous or broken."""
        if split is None and "/" in name:
            split, name = name.rsplit("/", 1)
        found = [s for s in self.scenarios if s.name == name and (split is None or s.split == split)]
        if not found:
            broken = [why for sid, why in self.broken.items()
                      if sid.rsplit("/", 1)[-1] == name and (split is None or sid == f"{split}/{name}")]
            if broken:
                raise ScenarioError(broken[0])
            raise ScenarioError(f"{self.root}: no scenario {name!r}" + (f" in split {split!r}" if split else ""))
        if len(found) > 1:
            raise ScenarioError(f"{self.root}: scenario {name!r} is in several splits; name one of {[s.split for s in found]}")
        return found[0]


def open_dataset(root: str | Path) -> Dataset:
    """Open ``<root>/<split>/<scenario>`` (or a single split folder, or a single scenario folder).

    A scenario that cannot be listed is logged and kept in ``Dataset.broken``; ScenarioError only when
    none can be.
    """
    root = Path(root).expanduser()
    if not root.is_dir():
        raise ScenarioError(f"{root}: dataset folder does not exist")
    if _is_scenario_dir(root):
        return Dataset(root=root, scenarios=[read_scenario(root)])
    subdirs = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
    if any(_is_scenario_dir(p) for p in subdirs):  # root is one split folder
        found = [(p, root.name) for p in subdirs if _is_scenario_dir(p)]
    else:
        found = [(p, split_dir.name) for split_dir in subdirs for p in sorted(split_dir.iterdir())
                 if p.is_dir() and not p.name.startswith(".") and _is_scenario_dir(p)]
    if not found:
        raise ScenarioError(f"{root}: no scenarios found (expected <split>/<scenario>/<cav_id>/<timestamp>.yaml)")
    scenarios, broken = [], {}
    for path, split in found:
        try:
            scenarios.append(read_scenario(path, split=split))
        except ScenarioError as exc:
            broken[f"{split}/{path.name}"] = str(exc)
    if not scenarios:
        raise ScenarioError(next(iter(broken.values())) if len(broken) == 1 else
                            f"{root}: no scenario can be read ({len(broken)} broken; first: {next(iter(broken.values()))})")
    for why in broken.values():
        log.warning("%s; the dataset's other scenarios are read", why)
    return Dataset(root=root, scenarios=scenarios, broken=broken)


@dataclass(frozen=True)
class Vehicle:
    """One vehicle listed in a CAV's YAML (CARLA world frame, metres, degrees)."""

    vehicle_id: str
    location: tuple[float, float, float]
    center: tuple[float, float, float]  # bounding-box centre relative to `location`, in the vehicle frame
    extent: tuple[float, float, float]  # half sizes
    angle: tuple[float, float, float]  # roll, yaw, pitch
    speed_kmh: float

    def box_to_world(self) -> torch.Tensor:
        """[4, 4] float64: the bounding box's frame (centred, axis-aligned with the box) -> world."""
        roll, yaw, pitch = self.angle
        t = pose_to_matrix([*self.location, roll, yaw, pitch])
        t[:3, 3] += t[:3, :3] @ torch.tensor(self.center, dtype=torch.float64)
        return t


@dataclass(frozen=True)
class CameraFrame:
    """One camera of a CAV at one timestamp; matrices for the image size actually loaded."""

    name: str
    intrinsic: torch.Tensor  # [3, 3] float64
    camera_to_lidar: torch.Tensor  # [4, 4] float64, UE4 camera axes -> LiDAR frame
    lidar_to_image: torch.Tensor  # [4, 4] float64: [u*d, v*d, d, 1] = M @ [x, y, z, 1] (d: depth)
    image_size: tuple[int, int]  # (width, height)
    image: np.ndarray | None  # [H, W, 3] uint8
    path: Path


@dataclass(frozen=True)
class CavFrame:
    """One CAV at one timestamp.

    ``vehicles`` is built when first asked for (a run's encoders never ask): `load_frame` only checks that
    the YAML's list would read, so a flawed list still fails the frame there, with the same error.
    """

    cav_id: str
    timestamp: str
    frame_index: int
    t_capture_ns: int
    lidar_pose: tuple[float, float, float, float, float, float]  # x, y, z, roll, yaw, pitch
    lidar_to_world: torch.Tensor  # [4, 4] float64
    ego_speed_kmh: float
    cameras: tuple[CameraFrame, ...]
    # the vehicles themselves, or (the YAML's dict, its path) to build them from on first use
    vehicles_of: tuple[Vehicle, ...] | tuple[dict, Path] = field(default=(), repr=False, compare=False)

    @functools.cached_property
    def vehicles(self) -> tuple[Vehicle, ...]:
        """The vehicles the CAV's YAML lists, sorted by id."""
        if len(self.vehicles_of) == 2 and isinstance(self.vehicles_of[0], dict):
            return _vehicles(*self.vehicles_of)
        return tuple(self.vehicles_of)


_YAML_MEMORY: OrderedDict[tuple[str, int, int], dict] = OrderedDict()
_YAML_MEMORY_SIZE = 256
_MEMORY_LOCK = threading.Lock()  # an agent reads frames on its encoder thread and poses on its main thread


def read_yaml(path: Path, *, cache_dir: Path | None = None) -> dict:
    """A frame's YAML as a dict; ScenarioError when missing, unparsable or not a mapping.

    PyYAML builds its objects in Python (about 14 ms for an OPV2V frame file, most of a live agent's
    frame budget), so parsed files are kept in memory and, with ``cache_dir`` (the scenario's, under the
    user's cache: scenarios/cache.py), as msgpack files there (0.1 ms to read), keyed by the YAML's size
    and modification time: an edited YAML is parsed again.
    The caller must not modify the returned dict.
    """
    try:
        st = path.stat()
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read YAML ({exc.strerror or exc})") from None
    key = (str(path), st.st_size, st.st_mtime_ns)
    with _MEMORY_LOCK:
        if key in _YAML_MEMORY:
            _YAML_MEMORY.move_to_end(key)
            return _YAML_MEMORY[key]
    cache_file = None if cache_dir is None else cache_dir / f"{path.parent.name}_{path.stem}.msgpack"
    signature = (FORMAT_VERSION, *key[1:])
    data = _read_yaml_cache(cache_file, signature) if cache_file is not None else None
    if data is None:
        data = _parse_yaml(path)
        if cache_file is not None:
            _write_yaml_cache(cache_file, signature, data)
    with _MEMORY_LOCK:
        _YAML_MEMORY[key] = data
        while len(_YAML_MEMORY) > _YAML_MEMORY_SIZE:
            _YAML_MEMORY.popitem(last=False)
    return data


def clear_yaml_memory() -> None:
    """Forget the YAMLs parsed in this process and the poses read from them (the msgpack files stay)."""
    with _MEMORY_LOCK:
        _YAML_MEMORY.clear()
        _POSE_MEMORY.clear()


def _yaml_problem(exc: yaml.YAMLError) -> str:
    """One line: the parser's problem and, where it knows it, the line."""
    if isinstance(exc, yaml.MarkedYAMLError) and exc.problem:
        mark = exc.problem_mark or exc.context_mark
        return f"line {mark.line + 1}: {exc.problem}" if mark is not None else exc.problem
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


def _parse_yaml(path: Path) -> dict:
    """The frame YAML through `FrameLoader` (numpy and tuple tags read as plain values, nothing executed)."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc).splitlines()[0]
        raise ScenarioError(f"{path}: cannot read YAML ({why})") from None
    try:
        data = load_frame_yaml(text)
    except TagRefused as exc:
        raise ScenarioError(f"{path}: line {exc.line}: YAML {exc.problem}") from None
    except yaml.YAMLError as exc:
        raise ScenarioError(f"{path}: corrupt YAML ({_yaml_problem(exc)})") from None
    if not isinstance(data, dict):
        raise ScenarioError(f"{path}: corrupt YAML (top level is {type(data).__name__}, not a mapping)")
    return data


def _read_yaml_cache(cache_file: Path, signature: tuple[int, ...]) -> dict | None:
    """The cached dict when the cache file is there, readable and made from this version of the YAML."""
    try:
        record = msgpack.unpackb(cache_file.read_bytes(), strict_map_key=False)
    except FileNotFoundError:
        return None
    except (OSError, ValueError, msgpack.UnpackException) as exc:
        log.warning("ignoring unreadable YAML cache %s: %s", cache_file, exc)
        return None
    if not isinstance(record, dict) or record.get("signature") != list(signature):
        return None
    data = record.get("data")
    return data if isinstance(data, dict) else None


def _write_yaml_cache(cache_file: Path, signature: tuple[int, ...], data: dict) -> None:
    """Atomic write (temp file + rename); YAML msgpack cannot hold, or an unwritable cache, goes uncached."""
    try:
        payload = msgpack.packb({"signature": list(signature), "data": data})
    except (TypeError, ValueError, OverflowError):
        return
    _write_atomic(cache_file, payload)


def _write_atomic(cache_file: Path, payload: bytes) -> None:
    """A cache file written whole or not at all (temp file + rename); an unwritable cache goes uncached."""
    try:
        cache_file.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=cache_file.parent, prefix=".tmp-", suffix=cache_file.suffix)
        with os.fdopen(fd, "wb") as f:
            f.write(payload)
        os.replace(tmp, cache_file)
    except OSError as exc:
        log.debug("cannot write cache %s: %s", cache_file, exc)


def _camera_pixels(png: Path, image_size: tuple[int, int] | None, *, images: bool,
                   cache_dir: Path | None) -> tuple[np.ndarray | None, tuple[int, int]]:
    """(the camera's RGB pixels [H, W, 3] uint8 at image_size, or as they are without one; None without
    images) and the PNG's own (width, height).

    A vehicle's camera hands it raw frames; a replay has to decode PNGs first (3.8 ms a 400 x 300 camera,
    against the encoder's 70 for all four), so with ``cache_dir`` each decoded, resized frame is
    also kept there (0.1 ms to read), keyed by the PNG's size and modification time and the size asked
    for: an edited PNG is decoded again. Decoding errors are never cached.
    """
    key = None
    if images and cache_dir is not None:
        try:
            st = png.stat()
        except OSError as exc:
            raise ScenarioError(f"{png}: camera image cannot be read ({exc.strerror or exc})") from None
        size = "x".join(map(str, image_size)) if image_size is not None else "native"
        key = (cache_dir / f"{png.parent.name}_{png.stem}_{size}.msgpack",
               [FORMAT_VERSION, st.st_size, st.st_mtime_ns])
        cached = _read_image_cache(*key)
        if cached is not None:
            return cached
    try:
        with Image.open(png) as im:
            width, height = im.size
            pixels = None
            if images:
                # Resized as the decoded image, not through a numpy copy of it: the same pixels in 3.8 ms
                # instead of 5.2 per camera (the default scenario's 400 x 300 PNGs, one thread).
                rgb = _as_rgb(im, png)
                if image_size is not None and tuple(image_size) != (width, height):
                    rgb = rgb.resize((int(image_size[0]), int(image_size[1])), Image.BILINEAR)
                pixels = np.asarray(rgb)
    except (OSError, UnidentifiedImageError) as exc:
        raise ScenarioError(f"{png}: camera image cannot be read ({exc})") from None
    if key is not None:
        _write_atomic(key[0], msgpack.packb({"signature": key[1], "source_size": [width, height],
                                             "shape": list(pixels.shape), "pixels": pixels.tobytes()}))
    return pixels, (width, height)


def decode_camera(png: Path) -> np.ndarray:
    """The PNG's RGB pixels [H, W, 3] uint8 at its own size, decoded from the file itself (no cache);
    ScenarioError naming it when it is missing or unreadable."""
    if not png.is_file():
        raise ScenarioError(f"{png}: camera image is missing")
    return _camera_pixels(png, None, images=True, cache_dir=None)[0]


_TO_RGB_BY_PIL = ("1", "L", "P", "LA", "PA", "RGBA", "RGBX")  # grey repeated, palette looked up, alpha dropped
_GREY_16 = ("I;16", "I;16B", "I;16L", "I")  # 16-bit grey PNGs (Pillow's convert("RGB") clips them to 255)


def _as_rgb(im: Image.Image, png: Path) -> Image.Image:
    """A decoded PNG as 8-bit RGB, or ScenarioError naming the file. 16-bit grey keeps its high byte, as
    Pillow itself reads 16-bit RGB and RGBA PNGs; an alpha channel is dropped (CARLA's is opaque)."""
    if im.mode == "RGB":
        return im
    if im.mode in _TO_RGB_BY_PIL:
        return im.convert("RGB")
    if im.mode in _GREY_16:
        grey = np.asarray(im).astype(np.int64)
        if grey.size and (grey.min() < 0 or grey.max() > 0xFFFF):
            raise ScenarioError(f"{png}: camera image is {im.mode} with values outside 0..65535, not a 16-bit PNG")
        return Image.fromarray(np.repeat((grey >> 8).astype(np.uint8)[..., None], 3, axis=2), "RGB")
    raise ScenarioError(f"{png}: camera image has mode {im.mode}; expected an 8- or 16-bit grey, palette, RGB or "
                        "RGBA PNG")


def _read_image_cache(cache_file: Path, signature: list[int]) -> tuple[np.ndarray, tuple[int, int]] | None:
    """The cached (pixels, source size) when the file is there, readable and made from this version of
    the PNG; anything else is decoded again."""
    try:
        record = msgpack.unpackb(cache_file.read_bytes())
    except FileNotFoundError:
        return None
    except (OSError, ValueError, msgpack.UnpackException) as exc:
        log.warning("ignoring unreadable image cache %s: %s", cache_file, exc)
        return None
    try:
        if record["signature"] != signature:
            return None
        shape = tuple(int(v) for v in record["shape"])
        pixels = np.frombuffer(record["pixels"], dtype=np.uint8).reshape(shape).copy()
        width, height = (int(v) for v in record["source_size"])
    except (KeyError, TypeError, ValueError) as exc:
        log.warning("ignoring unreadable image cache %s: %s", cache_file, exc)
        return None
    if len(shape) != 3 or shape[2] != 3:
        return None
    return pixels, (width, height)


def _floats(data: dict, key: str, shape: tuple[int, ...], path: Path) -> np.ndarray:
    if key not in data:
        raise ScenarioError(f"{path}: YAML has no {key!r}")
    try:
        arr = np.asarray(data[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise ScenarioError(f"{path}: YAML {key!r} is not numeric") from None
    if arr.shape != shape or not np.isfinite(arr).all():
        raise ScenarioError(f"{path}: YAML {key!r} must be {list(shape)} finite numbers, got shape {list(arr.shape)}")
    return arr


def _matrix_to_pose(m: np.ndarray) -> tuple[float, float, float, float, float, float]:
    """The inverse of pose_to_matrix (OpenCOOD's x_to_world): [4, 4] -> x, y, z, roll, yaw, pitch (degrees)."""
    pitch = math.degrees(math.asin(max(-1.0, min(1.0, float(m[2, 0])))))
    yaw = math.degrees(math.atan2(float(m[1, 0]), float(m[0, 0])))
    roll = math.degrees(math.atan2(-float(m[2, 1]), float(m[2, 2])))
    return float(m[0, 3]), float(m[1, 3]), float(m[2, 3]), roll, yaw, pitch


_POSE_EXPECTED = ("6 numbers [x, y, z, roll, yaw, pitch] (OPV2V, V2XSet, OPV2V-H) or a 4 x 4 LiDAR-to-world "
                  "matrix (V2V4Real)")


def _lidar_pose(data: dict, path: Path) -> tuple[tuple[float, ...], torch.Tensor]:
    """-> (x, y, z, roll, yaw, pitch), lidar_to_world [4, 4] float64, from either published form of the pose.

    A 4 x 4 matrix is used as it is (its 6 numbers are derived from it); it must be rigid: last row
    0 0 0 1 and a rotation block R with R^T R = I and det R = +1 to 1e-4.
    """
    if "lidar_pose" not in data:
        raise ScenarioError(f"{path}: YAML has no 'lidar_pose' (expected {_POSE_EXPECTED})")
    try:
        arr = np.asarray(data["lidar_pose"], dtype=np.float64)
    except (TypeError, ValueError):
        raise ScenarioError(f"{path}: YAML 'lidar_pose' is not numeric (expected {_POSE_EXPECTED})") from None
    if arr.shape not in ((6,), (4, 4)) or not np.isfinite(arr).all():
        raise ScenarioError(f"{path}: YAML 'lidar_pose' must be {_POSE_EXPECTED}, all finite, "
                            f"got shape {list(arr.shape)}")
    if arr.shape == (6,):
        return tuple(float(v) for v in arr), pose_to_matrix(arr.tolist())
    rot = arr[:3, :3]
    rigid = (np.abs(arr[3] - [0.0, 0.0, 0.0, 1.0]).max() <= 1e-9 and np.abs(rot.T @ rot - np.eye(3)).max() <= 1e-4
             and abs(np.linalg.det(rot) - 1.0) <= 1e-4)
    if not rigid:
        raise ScenarioError(f"{path}: YAML 'lidar_pose' is a 4 x 4 matrix but not a rigid transform "
                            "(last row 0 0 0 1, orthonormal rotation with determinant +1)")
    return _matrix_to_pose(arr), torch.from_numpy(arr.copy())


def _vehicles(data: dict, path: Path) -> tuple[Vehicle, ...]:
    raw = data.get("vehicles") or {}
    if not isinstance(raw, dict):
        raise ScenarioError(f"{path}: YAML 'vehicles' is not a mapping")
    out = []
    for vid, v in sorted(raw.items(), key=lambda kv: str(kv[0])):
        where = f"vehicles/{vid}"
        if not isinstance(v, dict):
            raise ScenarioError(f"{path}: YAML {where!r} is not a mapping")
        vals = {k: _three_floats(v, k, path) for k in ("location", "center", "extent", "angle")}
        out.append(Vehicle(vehicle_id=str(vid), speed_kmh=float(v.get("speed", 0.0)), **vals))
    return tuple(out)


_VEHICLE_FIELDS = ("location", "center", "extent", "angle")


def _vehicles_read(data: dict) -> bool:
    """Whether every vehicle the YAML lists reads without error in `_vehicles` (its checks in one numpy pass
    over all fields: 0.1 ms, not the 0.65 of building them); False when it cannot tell, and then `_vehicles`
    itself reads them, errors and all."""
    raw = data.get("vehicles") or {}
    if not isinstance(raw, dict):
        return False
    values = []
    try:
        for v in raw.values():
            if not isinstance(v, dict):
                return False
            float(v.get("speed", 0.0))
            values.extend(v[k] for k in _VEHICLE_FIELDS)
        if not values:
            return True
        arr = np.asarray(values, dtype=np.float64)
    except (KeyError, TypeError, ValueError, OverflowError):
        return False
    return arr.shape == (len(values), 3) and bool(np.isfinite(arr).all())


def _three_floats(data: dict, key: str, path: Path) -> tuple[float, float, float]:
    """data[key] as 3 finite floats: plain Python for a list of 3 numbers (an OPV2V frame lists tens of
    vehicles, 4 such fields each: through numpy that was 2.8 ms a frame), _floats' errors otherwise."""
    value = data.get(key)
    if isinstance(value, list | tuple) and len(value) == 3 and all(
            isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in value):
        return float(value[0]), float(value[1]), float(value[2])
    return tuple(float(x) for x in _floats(data, key, (3,), path))


def lidar_to_image_matrix(intrinsic: torch.Tensor, camera_to_lidar: torch.Tensor) -> torch.Tensor:
    """K [3, 3], camera (UE4 axes) -> LiDAR [4, 4] => [4, 4] float64 mapping LiDAR points to [u*d, v*d, d, 1]."""
    return torch.from_numpy(cameras.lidar_to_image_matrix(np.asarray(intrinsic, dtype=np.float64),
                                                          np.asarray(camera_to_lidar, dtype=np.float64)))


_VARIANTS_SEEN: set[tuple[str, str]] = set()  # (scenario folder, variant): each named once per process


def _camera_to_lidar(cam: dict, lidar_to_world: torch.Tensor, where: Path) -> torch.Tensor:
    """Camera (UE4 axes) to LiDAR [4, 4] float64 from ``cords`` and the LiDAR pose, checked against the
    ``extrinsic`` (scenarios/cameras.py); a variant other than the published one is logged once."""
    extrinsic = _floats(cam, "extrinsic", (4, 4), where)
    cords = _floats(cam, "cords", (6,), where) if "cords" in cam else None
    placement = cameras.camera_placement(cords=cords, extrinsic=extrinsic, lidar_to_world=lidar_to_world.numpy(),
                                         where=str(where))
    if placement.variant != cameras.PUBLISHED:
        seen = (str(where.parent.parent), placement.variant)
        if seen not in _VARIANTS_SEEN:
            _VARIANTS_SEEN.add(seen)
            log.warning("%s: camera geometry read as %s; cameras of this scenario read the same way are not "
                        "named again", where, placement.variant)
    return torch.from_numpy(placement.camera_to_lidar)


def _camera(
    data: dict, name: str, cav_dir: Path, timestamp: str, yaml_path: Path, lidar_to_world: torch.Tensor, *,
    images: bool, image_size: tuple[int, int] | None, image_cache: Path | None
) -> CameraFrame:
    """One camera of the frame; image_cache: the scenario's image cache folder (None reads the PNG itself)."""
    cam = data.get(name)
    if not isinstance(cam, dict):
        raise ScenarioError(
            f"{yaml_path}: YAML has no {name!r} mapping (expected camera0..camera3, each with 'intrinsic' 3 x 3 "
            "and 'extrinsic' 4 x 4, as OPV2V, V2XSet and OPV2V-H write them; a LiDAR-only frame such as "
            "V2V4Real's gives its pose but has no cameras to replay)"
        )
    where = Path(f"{yaml_path}#{name}")
    intrinsic = torch.from_numpy(_floats(cam, "intrinsic", (3, 3), where))
    camera_to_lidar = _camera_to_lidar(cam, lidar_to_world, where)
    png = cav_dir / f"{timestamp}_{name}.png"
    if not png.is_file():
        bundle = cav_dir / f"{timestamp}_imgs.hdf5"
        also = (f"; {bundle.name} is there, but OPV2V-H's HDF5 image bundles are not read: keep the PNGs"
                if bundle.is_file() else "")
        raise ScenarioError(f"{png}: camera image is missing (expected <timestamp>_{name}.png{also})")
    pixels, (width, height) = _camera_pixels(png, image_size, images=images, cache_dir=image_cache)
    cx, cy = float(intrinsic[0, 2]), float(intrinsic[1, 2])
    if abs(2.0 * cx - width) > 1.0 or abs(2.0 * cy - height) > 1.0:
        raise ScenarioError(
            f"{png}: image is {width}x{height} but its intrinsics have the principal point at "
            f"({cx:g}, {cy:g}), which is a {2 * cx:g}x{2 * cy:g} image"
        )
    if image_size is not None and tuple(image_size) != (width, height):
        new_w, new_h = int(image_size[0]), int(image_size[1])
        scale = torch.tensor([[new_w / width], [new_h / height], [1.0]], dtype=torch.float64)
        intrinsic = intrinsic * scale
        width, height = new_w, new_h
    return CameraFrame(
        name=name,
        intrinsic=intrinsic,
        camera_to_lidar=camera_to_lidar,
        lidar_to_image=lidar_to_image_matrix(intrinsic, camera_to_lidar),
        image_size=(width, height),
        image=pixels,
        path=png,
    )


def load_frame(
    scenario: Scenario,
    cav_id: str,
    timestamp: str,
    *,
    images: bool = True,
    image_size: tuple[int, int] | None = None,
    cached: bool = True,
) -> CavFrame:
    """Read one CAV's YAML and cameras at `timestamp`. `image_size` (W, H) resizes images and intrinsics;
    ``cached=False`` reads the files themselves, not what the disk caches made of them."""
    cav_dir = scenario.cav_path(cav_id)
    index = scenario.frame_index(timestamp)
    yaml_path = cav_dir / f"{timestamp}.yaml"
    data = read_yaml(yaml_path, cache_dir=scenario_cache_dir(scenario.path, "yaml") if cached else None)
    pose, lidar_to_world = _lidar_pose(data, yaml_path)
    speed = data.get("ego_speed", 0.0)
    if not isinstance(speed, int | float) or not math.isfinite(speed):
        raise ScenarioError(f"{yaml_path}: YAML 'ego_speed' is not a number")
    image_cache = scenario_cache_dir(scenario.path, "images") if cached else None  # once, not per camera (22 us)
    cameras = tuple(
        _camera(data, name, cav_dir, timestamp, yaml_path, lidar_to_world, images=images, image_size=image_size,
                image_cache=image_cache)
        for name in CAMERA_NAMES
    )
    return CavFrame(
        cav_id=cav_id,
        timestamp=timestamp,
        frame_index=index,
        t_capture_ns=scenario.t_capture_ns(index),
        lidar_pose=pose,
        lidar_to_world=lidar_to_world,
        ego_speed_kmh=float(speed),
        cameras=cameras,
        vehicles_of=(data, yaml_path) if _vehicles_read(data) else _vehicles(data, yaml_path),
    )


_POSE_MEMORY: OrderedDict[tuple[str, str, str], tuple[int, int, torch.Tensor]] = OrderedDict()
_POSE_MEMORY_SIZE = 1024


def load_lidar_pose(scenario: Scenario, cav_id: str, timestamp: str) -> torch.Tensor:
    """Only the LiDAR pose [4, 4] float64 of one CAV at `timestamp` (no images read; the YAML cached).

    A run reads each pose about 4 times (beacon, ground truth), 0.15 ms each, mostly building paths: a pose
    once read is kept in memory with its YAML's size and modification time and found again with one stat
    (an edited YAML is read again; a stat that fails takes the full path, with its errors).
    """
    if cav_id in scenario.cav_ids and timestamp in scenario.timestamps:
        name = os.path.join(str(scenario.path), cav_id, f"{timestamp}.yaml")
        try:
            st = os.stat(name)
        except OSError:
            st = None
        if st is not None and stat.S_ISREG(st.st_mode):
            key = (str(scenario.path), cav_id, timestamp)
            with _MEMORY_LOCK:
                kept = _POSE_MEMORY.get(key)
                if kept is not None and kept[:2] == (st.st_size, st.st_mtime_ns):
                    _POSE_MEMORY.move_to_end(key)
                    return kept[2].clone()
            pose = _read_lidar_pose(scenario, cav_id, timestamp)
            with _MEMORY_LOCK:
                _POSE_MEMORY[key] = (st.st_size, st.st_mtime_ns, pose.clone())
                while len(_POSE_MEMORY) > _POSE_MEMORY_SIZE:
                    _POSE_MEMORY.popitem(last=False)
            return pose
    return _read_lidar_pose(scenario, cav_id, timestamp)


def _read_lidar_pose(scenario: Scenario, cav_id: str, timestamp: str) -> torch.Tensor:
    yaml_path = scenario.cav_path(cav_id) / f"{timestamp}.yaml"
    scenario.frame_index(timestamp)
    if not yaml_path.is_file():
        raise ScenarioError(f"{yaml_path}: YAML is missing")
    data = read_yaml(yaml_path, cache_dir=scenario_cache_dir(scenario.path, "yaml"))
    return _lidar_pose(data, yaml_path)[1]
