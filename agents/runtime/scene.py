"""What one process of a run logs into the run's Rerun recording (``agents.recording`` says where it goes).

Entity paths (a small vocabulary): ``world`` (left-handed x-forward, y-right, z-up view
coordinates, FRU, and the class annotation context), ``world/<agent>`` (pose), ``world/<agent>/roi``,
``world/<agent>/cam/<camera>`` (pinhole and image), ``world/<ego>/received/<sender>``,
``world/<ego>/fused``, ``world/<ego>/occupancy``, ``world/<ego>/gt``, ``metrics/bytes/<sender>``,
``metrics/latency_ms/<sender>``, ``metrics/iou``, ``metrics/miou``. Timelines: ``frame``
(sequence) and ``sim_time`` (duration since the start of the run).
"""

from __future__ import annotations

import io
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
import PIL.Image
import rerun as rr
import rerun.blueprint as rrb
import torch

from vogs_cp.agents.recording import SCENE_FILE, RerunSpec, parse_rerun_spec, part_path
from vogs_cp_core import CLASS_NAMES, EMPTY_LABEL, Gaussians, VoxelGrid

APPLICATION_ID = "vogs-cp"
WORLD_VIEW_COORDINATES = rr.ViewCoordinates.FRU

# One colour per label 0..13, after CARLA's semantic palette.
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


def _jpeg(image: np.ndarray, quality: int) -> bytes:
    """uint8 [H, W, 3] RGB -> JPEG bytes, by Pillow as rerun's Image.compress does, without the rerun Image
    it builds first (0.27 against 0.92 ms for a 192 x 144 camera; 12 cameras a frame in a 3-CAV run)."""
    out = io.BytesIO()
    PIL.Image.fromarray(np.ascontiguousarray(image)).save(out, format="JPEG", quality=int(quality))
    return out.getvalue()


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
        if self.jpeg_quality:
            rec.log(path, rr.EncodedImage(contents=_jpeg(image, self.jpeg_quality), media_type="image/jpeg"))
        else:
            rec.log(path, rr.Image(image, color_model="RGB"))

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
        # One half size for every box: Boxes3D repeats the last half size over its centres (its instance
        # poses), and writing it once saved two thirds of the call (1.9 -> 0.6 ms for 12,000 voxels).
        half = np.asarray(grid.voxel_size, dtype=np.float32)[None] / 2  # [1, 3]
        for name, labels in (("occupancy", pred_labels), ("gt", gt_labels)):
            if labels is None:
                continue
            centres, ids = _voxel_boxes(_numpy(labels, dtype=np.uint8), grid)
            rec.log(
                f"world/{ego}/{name}",
                rr.Boxes3D(centers=centres, half_sizes=half, class_ids=ids, fill_mode="solid"),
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


def open_scene_logger(rerun: str, *, recording_id: str, process_name: str, out: Path, grid: VoxelGrid,
                      ego: str | None) -> SceneLogger | None:
    """This process's logger for a resolved ``--rerun`` value (None for ``none``), with the static parts
    logged; ``ego``: the run's first ego, whose process also sends the grid outline and the blueprint.
    Streaming modes also tee into ``<out>/scene.rrd``'s parts."""
    from vogs_cp.scenarios import CAMERA_NAMES

    spec = parse_rerun_spec(rerun)
    if spec.mode == "none":
        return None
    save_path = None if spec.mode == "save" else Path(out) / SCENE_FILE
    viz = SceneLogger(spec, recording_id=recording_id, process_name=process_name, save_path=save_path)
    viz.log_static(grid=grid, ego=ego, camera_names=CAMERA_NAMES)
    return viz
