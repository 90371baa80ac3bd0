"""Rerun logging of a run: every process logs into one recording id, so the viewer merges them.

How the processes of one run share a recording (rerun-sdk 0.41):

- ``save:PATH.rrd``: each process streams to its own part file ``<PATH stem>.parts/<process>.rrd``
  (a ``FileSink``; no display, no server, no port). After the processes exit, the launcher calls
  :func:`finish_recording`, which merges the parts with the bundled ``rerun rrd merge`` into PATH:
  one recording (same recording id), one blueprint.
- ``spawn[:PORT]`` / ``serve[:PORT]``: the launcher starts one ``rerun`` process with
  :func:`start_rerun_service` (a native viewer, or a headless gRPC proxy), bound to 127.0.0.1, and
  every process connects to it with a ``GrpcSink``. ``SceneLogger(save_path=...)`` also tees each
  process into part files, so a run can stream live and still leave ``scene.rrd`` behind.
- ``none``: :class:`SceneLogger` does nothing (callers need not branch).

Telemetry: the ``rerun`` executables we start (viewer, server, merge) run with ``CI=1``, which
rerun's analytics pipeline reads as "disabled" without touching the user's rerun config, unless
the caller passes ``telemetry=True``. The in-process SDK only logs; it sends no analytics.

Entity paths (a small vocabulary): ``world`` (left-handed x-forward, y-right, z-up view
coordinates, FRU, and the class annotation context), ``world/<agent>`` (pose), ``world/<agent>/roi``,
``world/<agent>/cam/<camera>`` (pinhole and image), ``world/<ego>/received/<sender>``,
``world/<ego>/fused``, ``world/<ego>/occupancy``, ``world/<ego>/gt``, ``metrics/bytes/<sender>``,
``metrics/latency_ms/<sender>``, ``metrics/iou``, ``metrics/miou``. Timelines: ``frame``
(sequence) and ``sim_time`` (duration since the start of the run).
"""

from __future__ import annotations

import logging
import math
import os
import re
import shutil
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Literal, NamedTuple

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import torch

from vogs_cp.errors import VogsCpError
from vogs_cp_core import EMPTY_LABEL, Gaussians, VoxelGrid

log = logging.getLogger(__name__)

DEFAULT_PORT = 9876
APPLICATION_ID = "vogs-cp"
WORLD_VIEW_COORDINATES = rr.ViewCoordinates.FRU

# One row per label 0..13 (DESIGN.md); colours after CARLA's semantic palette.
CLASS_NAMES: tuple[str, ...] = (
    "unknown",
    "building",
    "fence",
    "terrain",
    "pole",
    "road",
    "sidewalk",
    "vegetation",
    "vehicles",
    "wall",
    "guard rail",
    "traffic sign",
    "bridge",
    "empty",
)
CLASS_COLORS: tuple[tuple[int, int, int], ...] = (
    (0, 0, 0),
    (70, 70, 70),
    (100, 40, 40),
    (145, 170, 100),
    (153, 153, 153),
    (128, 64, 128),
    (244, 35, 232),
    (107, 142, 35),
    (0, 0, 142),
    (102, 102, 156),
    (180, 165, 180),
    (220, 220, 0),
    (150, 100, 100),
    (230, 230, 230),
)

_SPEC_FORMS = "save:PATH.rrd, spawn[:PORT], serve[:PORT], none"
_PROCESS_NAME = re.compile(r"[^A-Za-z0-9_.-]")


class RerunSpecError(VogsCpError):
    """A bad ``--rerun`` value."""


class RerunError(VogsCpError):
    """Rerun cannot do what the run asked: no executable, a busy port, a failed merge, a missing file."""


# --------------------------------------------------------------------------------------------
# The --rerun flag


@dataclass(frozen=True)
class RerunSpec:
    """Where a run's scene goes: ``mode`` save (``path``), spawn or serve (``port``), or none."""

    mode: Literal["save", "spawn", "serve", "none"]
    path: Path | None = None
    port: int | None = None

    @property
    def url(self) -> str:
        """The gRPC proxy URL that processes connect to (spawn and serve only)."""
        if self.port is None:
            raise RerunError(f"--rerun {self}: only spawn and serve have a gRPC URL")
        return f"rerun+http://127.0.0.1:{self.port}/proxy"

    def __str__(self) -> str:
        if self.mode == "save":
            return f"save:{self.path}"
        if self.mode == "none":
            return "none"
        return f"{self.mode}:{self.port}"


def parse_rerun_spec(text: str) -> RerunSpec:
    """Parse ``save:PATH.rrd | spawn[:PORT] | serve[:PORT] | none``; raises RerunSpecError."""
    mode, sep, arg = text.strip().partition(":")
    if mode == "none" and not sep:
        return RerunSpec("none")
    if mode == "save":
        if not arg or Path(arg).suffix != ".rrd":
            raise RerunSpecError(
                f"--rerun {text!r}: save needs a file path ending in .rrd (accepted: {_SPEC_FORMS})"
            )
        return RerunSpec("save", path=Path(arg))
    if mode in ("spawn", "serve"):
        if not sep:
            return RerunSpec(mode, port=DEFAULT_PORT)
        if not arg.isdigit() or not 1 <= int(arg) <= 65535:
            raise RerunSpecError(
                f"--rerun {text!r}: PORT must be an integer in 1..65535 (accepted: {_SPEC_FORMS})"
            )
        return RerunSpec(mode, port=int(arg))
    raise RerunSpecError(f"--rerun {text!r} is not one of {_SPEC_FORMS}")


# --------------------------------------------------------------------------------------------
# Files: one part per process, merged into one .rrd


def parts_dir(rrd_path: Path) -> Path:
    """The folder of per-process part files of ``rrd_path``: ``<dir>/<stem>.parts``."""
    rrd_path = Path(rrd_path)
    return rrd_path.with_name(f"{rrd_path.stem}.parts")


def part_path(rrd_path: Path, process_name: str) -> Path:
    """The part file that process ``process_name`` writes for ``rrd_path``."""
    if not process_name:
        raise RerunError("a Rerun process name must not be empty")
    return parts_dir(rrd_path) / f"{_PROCESS_NAME.sub('_', process_name)}.rrd"


def rerun_executable() -> Path:
    """The ``rerun`` CLI bundled with rerun-sdk (``rerun_cli/rerun``), else the one on PATH."""
    import rerun_cli

    bundled = Path(rerun_cli.__file__).parent / "rerun"
    if bundled.is_file():
        return bundled
    found = shutil.which("rerun")
    if found is None:
        raise RerunError(
            "the rerun executable was not found (rerun-sdk's rerun_cli/rerun, or `rerun` on PATH)"
        )
    return Path(found)


def rerun_env(*, telemetry: bool = False) -> dict[str, str]:
    """The environment for a ``rerun`` process: analytics off (``CI=1``) unless ``telemetry``."""
    env = dict(os.environ)
    if not telemetry:
        env["CI"] = "1"
        env.pop("FORCE_RERUN_ANALYTICS", None)
        env["TELEMETRY_ENABLED"] = "false"
    return env


def merge_recordings(paths: Sequence[Path], out_path: Path, *, telemetry: bool = False) -> Path:
    """Merge ``.rrd`` files (the same recording id from several processes) into ``out_path``.

    A part that a killed process left without its footer is still read as far as it goes.
    """
    paths = [Path(p) for p in paths]
    missing = [str(p) for p in paths if not p.is_file()]
    if not paths or missing:
        raise RerunError(
            f"cannot merge Rerun recordings into {out_path}: missing inputs {missing or '(none given)'}"
        )
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    cmd = [
        str(rerun_executable()),
        "rrd",
        "merge",
        "--continue-on-error",
        "-o",
        str(out_path),
        *map(str, paths),
    ]
    done = subprocess.run(
        cmd, env=rerun_env(telemetry=telemetry), capture_output=True, text=True, check=False
    )
    if done.returncode != 0 or not out_path.is_file():
        tail = (done.stderr or done.stdout).strip().splitlines()[-3:]
        raise RerunError(
            f"`rerun rrd merge` into {out_path} failed (exit {done.returncode}): {' | '.join(tail)}"
        )
    return out_path


def finish_recording(rrd_path: Path, *, telemetry: bool = False) -> Path | None:
    """Merge the part files of ``rrd_path`` into it and remove the parts; None when there are none.

    Call it once, after every process that logs into ``rrd_path`` has closed its SceneLogger.
    """
    folder = parts_dir(rrd_path)
    parts = sorted(folder.glob("*.rrd")) if folder.is_dir() else []
    if not parts:
        return None
    merged = merge_recordings(parts, rrd_path, telemetry=telemetry)
    shutil.rmtree(folder)
    log.info("Rerun recording of %d processes saved to %s", len(parts), merged)
    return merged


def view_command(rrd_path: Path) -> list[str]:
    """The command line that opens a saved recording in the native viewer."""
    return [str(rerun_executable()), str(rrd_path)]


# --------------------------------------------------------------------------------------------
# One rerun process per run for spawn / serve


@dataclass
class RerunService:
    """A ``rerun`` viewer or gRPC proxy that this process started; ``stop()`` ends it by PID."""

    spec: RerunSpec
    process: subprocess.Popen[bytes] | None = field(repr=False)

    @property
    def url(self) -> str:
        return self.spec.url

    @property
    def pid(self) -> int | None:
        return None if self.process is None else self.process.pid

    def stop(self, *, timeout_s: float = 5.0) -> None:
        """Terminate the process (a viewer the user opened before us is left alone)."""
        if self.process is None or self.process.poll() is not None:
            return
        self.process.terminate()
        try:
            self.process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait(timeout=timeout_s)


def _port_accepts(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


def start_rerun_service(
    spec: RerunSpec, *, telemetry: bool = False, ready_timeout_s: float = 15.0, log_path: Path | None = None
) -> RerunService | None:
    """Start the run's one viewer (spawn) or headless gRPC proxy (serve), bound to 127.0.0.1.

    Returns once the port accepts connections; None for save and none, which need no process.
    For spawn, a viewer already listening on the port is reused (as ``rr.spawn`` does); for
    serve, a busy port is an error. The process's output goes to ``log_path`` (else nowhere).
    A spawned viewer runs in its own session, so it outlives the run (and a Ctrl-C of it) until
    the user closes it: call ``stop()`` on a serve service at the end of a run, not on spawn.
    """
    if spec.mode not in ("spawn", "serve"):
        return None
    assert spec.port is not None
    if _port_accepts(spec.port):
        if spec.mode == "spawn":
            log.info("a Rerun viewer already listens on 127.0.0.1:%d: logging to it", spec.port)
            return RerunService(spec, None)
        raise RerunError(f"--rerun {spec}: port {spec.port} on 127.0.0.1 is already in use")
    cmd = [str(rerun_executable()), "--bind", "127.0.0.1", "--port", str(spec.port)]
    if spec.mode == "serve":
        cmd.append("--serve-grpc")
    else:
        cmd += ["--expect-data-soon", "--hide-welcome-screen"]
    # Output to a file, never a pipe nobody reads: a full pipe would block the server mid-run.
    log_file = open(log_path, "wb") if log_path is not None else tempfile.TemporaryFile()  # noqa: SIM115
    with log_file:
        process = subprocess.Popen(
            cmd,
            env=rerun_env(telemetry=telemetry),
            stdout=log_file,
            stderr=subprocess.STDOUT,
            start_new_session=spec.mode == "spawn",
        )
        _wait_listening(spec, process, cmd, log_file, ready_timeout_s)
    log.info(
        "Rerun %s on %s (pid %d)", "viewer" if spec.mode == "spawn" else "gRPC server", spec.url, process.pid
    )
    return RerunService(spec, process)


def _wait_listening(
    spec: RerunSpec, process: subprocess.Popen[bytes], cmd: list[str], log_file: IO[bytes], timeout_s: float
) -> None:
    assert spec.port is not None
    deadline = time.monotonic() + timeout_s
    while not _port_accepts(spec.port):
        if process.poll() is not None:
            log_file.seek(0)
            err = log_file.read().decode(errors="replace").strip().splitlines()[-2:]
            raise RerunError(
                f"--rerun {spec}: `{' '.join(cmd)}` exited with {process.returncode}: {' | '.join(err)}"
            )
        if time.monotonic() > deadline:
            RerunService(spec, process).stop()
            raise RerunError(
                f"--rerun {spec}: rerun did not listen on 127.0.0.1:{spec.port} within {timeout_s} s"
            )
        time.sleep(0.05)


# --------------------------------------------------------------------------------------------
# Logging


class CameraView(NamedTuple):
    """One camera of an agent at one frame; a plain 4-tuple works the same.

    image: uint8 [H, W, 3]; intrinsic: [3, 3] (OpenCV pixels: u right, v down);
    camera_to_lidar: [4, 4] in the dataset's camera axes (UE4: x forward, y right, z up), as
    OPV2V's ``extrinsic``.
    """

    name: str
    image: np.ndarray  # [H, W, 3] uint8
    intrinsic: np.ndarray  # [3, 3]
    camera_to_lidar: np.ndarray  # [4, 4]


def default_blueprint(*, ego: str, camera_names: Sequence[str] = ()) -> rrb.Blueprint:
    """The 3D scene, the ego's cameras and the metric time series."""
    cams = [
        rrb.Spatial2DView(origin=f"world/{ego}/cam/{name}", name=f"{ego} {name}") for name in camera_names
    ]
    series = rrb.Vertical(
        rrb.TimeSeriesView(origin="metrics/bytes", name="bytes per message"),
        rrb.TimeSeriesView(origin="metrics/latency_ms", name="latency (ms)"),
        rrb.TimeSeriesView(origin="metrics", contents=["metrics/iou", "metrics/miou"], name="IoU / mIoU (%)"),
    )
    scene = rrb.Spatial3DView(origin="world", name="scene")
    right = rrb.Vertical(rrb.Grid(*cams), series, row_shares=[1, 1]) if cams else series
    return rrb.Blueprint(rrb.Horizontal(scene, right, column_shares=[3, 2]))


def _numpy(x: np.ndarray | torch.Tensor, *, dtype: type = np.float32) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)


def _check_shape(name: str, value: np.ndarray, shape: tuple[int | None, ...]) -> None:
    if value.ndim != len(shape) or any(s is not None and s != v for s, v in zip(shape, value.shape)):
        want = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
        raise ValueError(f"{name} must have shape {want}, got {list(value.shape)}")


def _voxel_boxes(labels: np.ndarray, grid: VoxelGrid) -> tuple[np.ndarray, np.ndarray]:
    """labels uint8 [X, Y, Z] -> (centres [N, 3], class ids [N]) of voxels labelled 1..12."""
    _check_shape("labels", labels, grid.shape)
    idx = np.argwhere((labels >= 1) & (labels < EMPTY_LABEL))  # [N, 3]
    lo = np.asarray(grid.range_min, dtype=np.float32)
    size = np.asarray(grid.voxel_size, dtype=np.float32)
    centres = lo + (idx.astype(np.float32) + 0.5) * size  # [N, 3]
    return centres, labels[tuple(idx.T)].astype(np.uint16)


class SceneLogger:
    """One process's view of the run's Rerun recording.

    Every process of a run creates one with the same ``recording_id`` and its own
    ``process_name`` (the agent id, "launcher", ...). Per-frame methods take ``frame`` and
    ``t_sim_ns`` themselves, so Zenoh callback threads log at the right time. ``save_path``
    additionally tees into part files of that .rrd (merged by :func:`finish_recording`).
    """

    def __init__(
        self,
        spec: RerunSpec,
        *,
        recording_id: str,
        process_name: str,
        application_id: str = APPLICATION_ID,
        save_path: Path | None = None,
        jpeg_quality: int | None = 80,
    ) -> None:
        self.spec = spec
        self.process_name = process_name
        self.jpeg_quality = jpeg_quality
        self._named_series: set[str] = set()
        files = [p for p in (spec.path if spec.mode == "save" else None, save_path) if p is not None]
        sinks: list[rr.FileSink | rr.GrpcSink] = []
        for rrd in dict.fromkeys(Path(p) for p in files):
            part = part_path(rrd, process_name)
            part.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(part))
        if spec.mode in ("spawn", "serve"):
            sinks.append(rr.GrpcSink(spec.url))
        self._rec: rr.RecordingStream | None = None
        if sinks:
            self._rec = rr.RecordingStream(application_id, recording_id=recording_id)
            self._rec.set_sinks(*sinks)

    @property
    def enabled(self) -> bool:
        return self._rec is not None

    def _at(self, frame: int, t_sim_ns: int) -> rr.RecordingStream | None:
        if self._rec is not None:
            self._rec.set_time("frame", sequence=int(frame))
            self._rec.set_time("sim_time", duration=np.timedelta64(int(t_sim_ns), "ns"))
        return self._rec

    def log_static(
        self,
        *,
        grid: VoxelGrid,
        class_names: Sequence[str] = CLASS_NAMES,
        class_colors: Sequence[tuple[int, int, int]] = CLASS_COLORS,
        ego: str | None = None,
        camera_names: Sequence[str] = (),
    ) -> None:
        """Class annotation context and view coordinates on ``world``; with ``ego``, also the
        outline of its voxel grid and the default blueprint (send it from one process only)."""
        if self._rec is None:
            return
        if len(class_names) != len(class_colors):
            raise ValueError(f"{len(class_names)} class names but {len(class_colors)} class colours")
        infos = [
            rr.AnnotationInfo(id=i, label=n, color=c)
            for i, (n, c) in enumerate(zip(class_names, class_colors))
        ]
        self._rec.log("world", rr.AnnotationContext(infos), static=True)
        # CARLA / OPV2V: x forward, y right, z up, a left-handed z-up frame; all math stays in it.
        # FRU names those exact axes (rerun's LEFT_HAND_Z_UP is RBU: same handedness and up axis).
        self._rec.log("world", WORLD_VIEW_COORDINATES, static=True)
        if ego is not None:
            lo, hi = np.asarray(grid.range_min), np.asarray(grid.range_max)
            self._rec.log(
                f"world/{ego}/grid",
                rr.Boxes3D(mins=[lo], sizes=[hi - lo], colors=[(90, 90, 90)]),
                static=True,
            )
            self._rec.send_blueprint(default_blueprint(ego=ego, camera_names=camera_names), make_active=True)

    def log_agent(
        self,
        agent: str,
        *,
        frame: int,
        t_sim_ns: int,
        pose: np.ndarray | torch.Tensor,
        roi_min: Sequence[float] | np.ndarray | torch.Tensor,
        roi_max: Sequence[float] | np.ndarray | torch.Tensor,
        cameras: Iterable[CameraView | tuple[str, np.ndarray, np.ndarray, np.ndarray]] = (),
    ) -> None:
        """``world/<agent>`` pose [4, 4] (agent frame -> world or ego frame), its ROI box (in its
        own frame) and, for each camera, a pinhole frustum with the image."""
        rec = self._at(frame, t_sim_ns)
        if rec is None:
            return
        pose = _numpy(pose, dtype=np.float64)
        _check_shape("pose", pose, (4, 4))
        lo, hi = _numpy(roi_min), _numpy(roi_max)
        _check_shape("roi_min", lo, (3,))
        _check_shape("roi_max", hi, (3,))
        rec.log(f"world/{agent}", rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
        rec.log(f"world/{agent}/roi", rr.Boxes3D(mins=[lo], sizes=[hi - lo], labels=[f"ROI {agent}"]))
        for name, image, intrinsic, camera_to_lidar in cameras:
            self._log_camera(rec, f"world/{agent}/cam/{name}", image, intrinsic, camera_to_lidar)

    def _log_camera(
        self,
        rec: rr.RecordingStream,
        path: str,
        image: np.ndarray,
        intrinsic: np.ndarray,
        camera_to_lidar: np.ndarray,
    ) -> None:
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"{path}: image must be uint8 [H, W, 3], got {image.dtype} {list(image.shape)}")
        k, ext = _numpy(intrinsic), _numpy(camera_to_lidar, dtype=np.float64)
        _check_shape(f"{path} intrinsic", k, (3, 3))
        _check_shape(f"{path} camera_to_lidar", ext, (4, 4))
        h, w = image.shape[:2]
        rec.log(path, rr.Transform3D(translation=ext[:3, 3], mat3x3=ext[:3, :3]))
        # UE4 camera axes (x forward, y right, z up): rerun maps them to its pixel convention.
        rec.log(path, rr.Pinhole(image_from_camera=k, resolution=[w, h], camera_xyz=rr.ViewCoordinates.FRU))
        img = rr.Image(image, color_model="RGB")
        rec.log(path, img.compress(jpeg_quality=self.jpeg_quality) if self.jpeg_quality else img)

    def log_gaussians(
        self,
        path: str,
        gaussians: Gaussians,
        *,
        frame: int,
        t_sim_ns: int,
        opacity_threshold: float = 0.1,
        sigmas: float = 1.0,
    ) -> int:
        """Ellipsoids at ``path`` (``world/<ego>/received/<sender>``, ``world/<ego>/fused``) with
        half sizes ``sigmas`` x scale, class ids argmax + 1; Gaussians under the opacity threshold
        or of class empty are not drawn. Returns how many were logged."""
        rec = self._at(frame, t_sim_ns)
        if rec is None:
            return 0
        labels = gaussians.semantics.argmax(dim=-1) + 1  # [P]
        keep = (gaussians.opacities >= opacity_threshold) & (labels != EMPTY_LABEL)  # [P]
        g = gaussians[keep]
        quats_xyzw = g.rotations[:, [1, 2, 3, 0]]  # [N, 4]: ours are (w, x, y, z)
        rec.log(
            path,
            rr.Ellipsoids3D(
                centers=_numpy(g.means),
                half_sizes=_numpy(g.scales) * sigmas,
                quaternions=_numpy(quats_xyzw),
                class_ids=_numpy(labels[keep], dtype=np.uint16),
                fill_mode="solid",
            ),
        )
        return len(g)

    def log_occupancy(
        self,
        ego: str,
        *,
        frame: int,
        t_sim_ns: int,
        pred_labels: np.ndarray | torch.Tensor,
        gt_labels: np.ndarray | torch.Tensor | None = None,
        grid: VoxelGrid,
    ) -> None:
        """Boxes of the voxels labelled 1..12 (unknown and empty are not drawn) at
        ``world/<ego>/occupancy`` (prediction) and ``world/<ego>/gt``, in the ego frame."""
        rec = self._at(frame, t_sim_ns)
        if rec is None:
            return
        half = np.asarray(grid.voxel_size, dtype=np.float32) / 2
        for name, labels in (("occupancy", pred_labels), ("gt", gt_labels)):
            if labels is None:
                continue
            centres, ids = _voxel_boxes(_numpy(labels, dtype=np.uint8), grid)
            half_sizes = np.broadcast_to(half, centres.shape)  # [N, 3]
            rec.log(
                f"world/{ego}/{name}",
                rr.Boxes3D(centers=centres, half_sizes=half_sizes, class_ids=ids, fill_mode="solid"),
            )

    def log_metrics(
        self,
        ego: str,
        *,
        frame: int,
        t_sim_ns: int,
        bytes_by_sender: Mapping[str, float],
        latency_ms_by_sender: Mapping[str, float | None],
        iou: float | None = None,
        miou: float | None = None,
    ) -> None:
        """Scalars ``metrics/bytes/<sender>``, ``metrics/latency_ms/<sender>`` (series named
        "<sender> -> <ego>"), ``metrics/iou`` and ``metrics/miou`` (percent). None or NaN
        values (a lost packet, an unscored frame) leave a gap."""
        rec = self._at(frame, t_sim_ns)
        if rec is None:
            return
        values: dict[str, float | None] = {f"metrics/bytes/{s}": v for s, v in bytes_by_sender.items()}
        values |= {f"metrics/latency_ms/{s}": v for s, v in latency_ms_by_sender.items()}
        for path in values:
            if path not in self._named_series:
                sender = path.rsplit("/", 1)[1]
                rec.log(path, rr.SeriesLines(names=f"{sender} -> {ego}"), static=True)
                self._named_series.add(path)
        values |= {"metrics/iou": iou, "metrics/miou": miou}
        for path, value in values.items():
            if value is not None and math.isfinite(value):
                rec.log(path, rr.Scalars(float(value)))

    def close(self) -> None:
        """Flush and close the sinks (a part file gets its footer); safe to call twice."""
        if self._rec is not None:
            self._rec.flush()
            self._rec.disconnect()
            self._rec = None

    def __enter__(self) -> SceneLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
