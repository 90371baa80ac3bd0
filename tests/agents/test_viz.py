"""Rerun logging: the --rerun flag, a two-process saved scene read back with Rerun's own reader,
the serve service on 127.0.0.1, and `vogs-cp view`."""

from __future__ import annotations

import shlex
import subprocess
import sys
import time
import zlib
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
import torch
from proc_helpers import child_env
from rerun.chunk import RrdReader

from vogs_cp.agents import recording as viz
from vogs_cp.agents.recording import (
    RerunError,
    RerunSpec,
    RerunSpecError,
    finish_recording,
    parse_rerun_spec,
    part_path,
    start_rerun_service,
)
from vogs_cp.agents.runtime.scene import CLASS_COLORS, SceneLogger
from vogs_cp.cli import main as cli_main
from vogs_cp_core import CLASS_NAMES, Gaussians, VoxelGrid

FRAMES = (0, 1, 2)
PERIOD_NS = 100_000_000
EGO, PEER = "641", "-1"
RECORDING_ID = "run-test-viz"
GRID = VoxelGrid(range_min=(-4.0, -4.0, -1.0), range_max=(4.0, 4.0, 1.0), shape=(8, 8, 4))
CAMERA_NAMES = ("camera0", "camera1")


def scene_gaussians(frame: int, agent: str) -> Gaussians:
    """Random Gaussians, reproducible from (frame, agent) in both the writer and the test."""
    gen = torch.Generator().manual_seed(1000 * frame + zlib.crc32(agent.encode()) % 997)
    p = 40
    rotations = torch.nn.functional.normalize(torch.randn(p, 4, generator=gen), dim=-1)
    return Gaussians(
        torch.randn(p, 3, generator=gen) * 3,
        torch.rand(p, 3, generator=gen) * 0.5 + 0.05,
        rotations * torch.sign(rotations[:, :1]),
        torch.rand(p, generator=gen),
        torch.rand(p, 13, generator=gen),
    )


def scene_labels(frame: int, which: str) -> np.ndarray:
    rng = np.random.default_rng(10 * frame + (which == "gt"))
    return rng.integers(0, 14, size=GRID.shape).astype(np.uint8)  # [X, Y, Z], 0..13


def write_process(agent: str, rrd_path: str) -> None:
    """One process of the synthetic run (the body of each subprocess)."""
    spec = parse_rerun_spec(f"save:{rrd_path}")
    is_ego = agent == EGO
    with SceneLogger(spec, recording_id=RECORDING_ID, process_name=agent) as logger:
        logger.log_static(grid=GRID, ego=EGO if is_ego else None, camera_names=CAMERA_NAMES)
        k = np.array([[335.6, 0.0, 40.0], [0.0, 335.6, 30.0], [0.0, 0.0, 1.0]])
        for f in FRAMES:
            t = f * PERIOD_NS
            pose = np.eye(4)
            pose[:3, 3] = [2.0 * f, 0.0 if is_ego else 5.0, 0.0]
            cams = [
                (n, np.full((60, 80, 3), 40 * i, np.uint8), k, np.eye(4)) for i, n in enumerate(CAMERA_NAMES)
            ]
            logger.log_agent(
                agent,
                frame=f,
                t_sim_ns=t,
                pose=pose,
                roi_min=[-20, -20, -2.3],
                roi_max=[20, 20, 0.9],
                cameras=cams,
            )
            if not is_ego:
                continue
            logger.log_gaussians(
                f"world/{EGO}/received/{PEER}", scene_gaussians(f, PEER), frame=f, t_sim_ns=t
            )
            logger.log_gaussians(f"world/{EGO}/fused", scene_gaussians(f, EGO), frame=f, t_sim_ns=t)
            logger.log_occupancy(
                EGO,
                frame=f,
                t_sim_ns=t,
                pred_labels=scene_labels(f, "pred"),
                gt_labels=torch.from_numpy(scene_labels(f, "gt")),
                grid=GRID,
            )
            logger.log_metrics(
                EGO,
                frame=f,
                t_sim_ns=t,
                bytes_by_sender={PEER: 1000.0 + f},
                latency_ms_by_sender={PEER: None if f == 1 else 10.0 + f},
                iou=50.0 + f,
                miou=20.0 + f,
            )


def read_columns(path: Path) -> dict[tuple[str, str], dict[int | None, list]]:
    """(entity, component column) -> {frame (None if static): row value} over every chunk."""
    out: dict[tuple[str, str], dict[int | None, list]] = defaultdict(dict)
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        frames = (
            batch.column("frame").to_pylist() if "frame" in batch.schema.names else [None] * batch.num_rows
        )
        for name in batch.schema.names:
            if ":" in name:
                for frame, value in zip(frames, batch.column(name).to_pylist()):
                    out[(chunk.entity_path, name)][frame] = value
    return out


@pytest.fixture(scope="module")
def saved_scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two processes (the ego and a peer) log 3 frames to save:<tmp>/scene.rrd, then merged."""
    rrd = tmp_path_factory.mktemp("run") / "scene.rrd"
    here = Path(__file__).parent
    script = (
        f"import sys; sys.path[:0] = [{str(here)!r}, {str(here.parent)!r}]; import test_viz; "
        "test_viz.write_process(sys.argv[1], sys.argv[2])"
    )
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", script, agent, str(rrd)], env=child_env(), stderr=subprocess.PIPE
        )
        for agent in (EGO, PEER)
    ]
    for proc in procs:
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err.decode()
    assert sorted(p.name for p in viz.parts_dir(rrd).iterdir()) == [f"{PEER}.rrd", f"{EGO}.rrd"]
    assert finish_recording(rrd) == rrd
    return rrd


def test_parse_rerun_spec_accepts_the_documented_forms() -> None:
    assert parse_rerun_spec("save:out/scene.rrd") == RerunSpec("save", path=Path("out/scene.rrd"))
    assert parse_rerun_spec("spawn") == RerunSpec("spawn", port=9876)
    assert parse_rerun_spec("serve") == RerunSpec("serve", port=9876)
    assert parse_rerun_spec("serve:9000").url == "rerun+http://127.0.0.1:9000/proxy"
    assert parse_rerun_spec("none") == RerunSpec("none")


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("bogus", "--rerun 'bogus' is not one of save:PATH.rrd, spawn[:PORT], serve[:PORT], none"),
        ("save:", "--rerun 'save:': save needs a file path ending in .rrd"),
        ("save:out.txt", "--rerun 'save:out.txt': save needs a file path ending in .rrd"),
        ("serve:70000", "--rerun 'serve:70000': PORT must be an integer in 1..65535"),
        ("spawn:abc", "--rerun 'spawn:abc': PORT must be an integer in 1..65535"),
        ("none:x", "--rerun 'none:x' is not one of"),
    ],
)
def test_parse_rerun_spec_rejects_bad_values(text: str, message: str) -> None:
    with pytest.raises(RerunSpecError) as info:
        parse_rerun_spec(text)
    assert str(info.value).startswith(message)


def test_part_paths_keep_process_names_apart(tmp_path: Path) -> None:
    rrd = tmp_path / "scene.rrd"
    assert part_path(rrd, "641") == tmp_path / "scene.parts" / "641.rrd"
    assert part_path(rrd, "a/b") == tmp_path / "scene.parts" / "a_b.rrd"
    assert finish_recording(rrd) is None


def test_saved_scene_is_one_recording_with_a_blueprint(saved_scene: Path) -> None:
    reader = RrdReader(saved_scene)
    assert [r.recording_id for r in reader.recordings()] == [RECORDING_ID]
    assert len(reader.blueprints()) == 1
    assert not viz.parts_dir(saved_scene).exists()


def test_every_entity_holds_data_for_every_frame(saved_scene: Path) -> None:
    columns = read_columns(saved_scene)
    expected = [(f"/world/{a}", "Transform3D:translation") for a in (EGO, PEER)]
    expected += [(f"/world/{a}/roi", "Boxes3D:half_sizes") for a in (EGO, PEER)]
    for a in (EGO, PEER):
        for cam in CAMERA_NAMES:
            path = f"/world/{a}/cam/{cam}"
            expected += [
                (path, "Pinhole:image_from_camera"),
                (path, "EncodedImage:blob"),
                (path, "Transform3D:mat3x3"),
            ]
    expected += [
        (f"/world/{EGO}/received/{PEER}", "Ellipsoids3D:centers"),
        (f"/world/{EGO}/fused", "Ellipsoids3D:centers"),
        (f"/world/{EGO}/occupancy", "Boxes3D:centers"),
        (f"/world/{EGO}/gt", "Boxes3D:centers"),
        (f"/metrics/bytes/{PEER}", "Scalars:scalars"),
        ("/metrics/iou", "Scalars:scalars"),
        ("/metrics/miou", "Scalars:scalars"),
    ]
    for key in expected:
        assert sorted(columns[key]) == list(FRAMES), key
    # A lost packet (latency None) leaves a gap rather than a fake value.
    assert columns[(f"/metrics/latency_ms/{PEER}", "Scalars:scalars")] == {0: [10.0], 2: [12.0]}
    assert columns[("/metrics/miou", "Scalars:scalars")] == {f: [20.0 + f] for f in FRAMES}
    assert columns[(f"/world/{PEER}", "Transform3D:translation")][2] == [[4.0, 5.0, 0.0]]


def test_world_declares_the_left_handed_dataset_frame_and_classes(saved_scene: Path) -> None:
    columns = read_columns(saved_scene)
    fru = [[d.value for d in rr.ViewCoordinates.FRU.coordinates]]
    assert columns[("/world", "ViewCoordinates:xyz")][None] == fru
    assert fru == [[5, 3, 1]]  # forward, right, up: x cross y is down, so left-handed, z up
    (context,) = columns[("/world", "AnnotationContext:context")][None]
    infos = {c["class_id"]: c["class_description"]["info"] for c in context}
    assert {i: info["label"] for i, info in infos.items()} == dict(enumerate(CLASS_NAMES))
    # Colours are packed RGBA: road (128, 64, 128) opaque.
    assert infos[5]["color"] == (128 << 24) | (64 << 16) | (128 << 8) | 255
    assert {i: info["color"] >> 8 for i, info in infos.items()} == {
        i: (r << 16) | (g << 8) | b for i, (r, g, b) in enumerate(CLASS_COLORS)
    }
    assert len(CLASS_NAMES) == len(CLASS_COLORS) == 14


def test_gaussians_are_thresholded_and_carry_class_ids_and_xyzw_quaternions(saved_scene: Path) -> None:
    columns = read_columns(saved_scene)
    for f in FRAMES:
        g = scene_gaussians(f, PEER)
        labels = g.semantics.argmax(dim=-1) + 1
        keep = (g.opacities >= 0.1) & (labels != 13)
        row = {
            name: columns[(f"/world/{EGO}/received/{PEER}", f"Ellipsoids3D:{name}")][f]
            for name in ("centers", "half_sizes", "quaternions", "class_ids")
        }
        assert len(row["centers"]) == int(keep.sum()) > 0
        assert row["class_ids"] == labels[keep].tolist()
        np.testing.assert_allclose(row["centers"], g.means[keep].numpy(), rtol=1e-6)
        np.testing.assert_allclose(row["half_sizes"], g.scales[keep].numpy(), rtol=1e-6)
        w, x, y, z = g.rotations[keep].unbind(-1)
        np.testing.assert_allclose(row["quaternions"], torch.stack([x, y, z, w], -1).numpy(), rtol=1e-6)


def test_occupancy_boxes_are_the_occupied_voxels_at_their_centres(saved_scene: Path) -> None:
    columns = read_columns(saved_scene)
    for f in FRAMES:
        for entity, which in (("occupancy", "pred"), ("gt", "gt")):
            labels = scene_labels(f, which)
            occupied = (labels >= 1) & (labels <= 12)
            ids = columns[(f"/world/{EGO}/{entity}", "Boxes3D:class_ids")][f]
            centres = np.asarray(columns[(f"/world/{EGO}/{entity}", "Boxes3D:centers")][f])
            assert sorted(ids) == sorted(labels[occupied].tolist())
            # Voxel (i, j, k) of a 1 m x 1 m x 0.5 m grid from (-4, -4, -1) has its centre here:
            i, j, k = np.argwhere(occupied)[0]
            assert [-3.5 + i, -3.5 + j, -0.75 + 0.5 * k] in centres.tolist()
    halves = columns[(f"/world/{EGO}/gt", "Boxes3D:half_sizes")][0]
    assert halves == [[0.5, 0.5, 0.25]]  # one half size, repeated over the centres


def test_camera_is_a_pinhole_in_the_dataset_camera_axes(saved_scene: Path) -> None:
    columns = read_columns(saved_scene)
    path = f"/world/{EGO}/cam/camera0"
    assert columns[(path, "Pinhole:resolution")][0] == [[80.0, 60.0]]
    assert columns[(path, "Pinhole:camera_xyz")][0] == [[5, 3, 1]]
    assert columns[(path, "EncodedImage:media_type")][0] == ["image/jpeg"]
    import io

    import PIL.Image

    blob = columns[(f"/world/{EGO}/cam/camera1", "EncodedImage:blob")][0][0]  # camera1's image is 40 everywhere
    decoded = np.asarray(PIL.Image.open(io.BytesIO(bytes(blob))))
    assert decoded.shape == (60, 80, 3) and int(np.abs(decoded.astype(int) - 40).max()) <= 2


def test_none_spec_logs_nothing_and_writes_nothing(tmp_path: Path) -> None:
    logger = SceneLogger(RerunSpec("none"), recording_id="x", process_name="641")
    assert not logger.enabled
    g = scene_gaussians(0, EGO)
    assert logger.log_gaussians("world/641/fused", g, frame=0, t_sim_ns=0) == 0
    logger.log_agent("641", frame=0, t_sim_ns=0, pose=np.eye(4), roi_min=[0, 0, 0], roi_max=[1, 1, 1])
    logger.close()
    assert list(tmp_path.iterdir()) == []


def test_bad_shapes_name_the_argument(tmp_path: Path) -> None:
    spec = RerunSpec("save", path=tmp_path / "s.rrd")
    with SceneLogger(spec, recording_id="x", process_name="641") as logger:
        with pytest.raises(ValueError, match=r"pose must have shape \[4, 4\], got \[3, 4\]"):
            logger.log_agent(
                "641", frame=0, t_sim_ns=0, pose=np.eye(4)[:3], roi_min=[0, 0, 0], roi_max=[1, 1, 1]
            )
        with pytest.raises(ValueError, match=r"labels must have shape \[8, 8, 4\], got \[8, 8\]"):
            logger.log_occupancy(
                "641", frame=0, t_sim_ns=0, pred_labels=np.zeros((8, 8), np.uint8), grid=GRID
            )


def _listening_addresses(port: int) -> set[str]:
    """Local addresses (hex, as /proc/net/tcp* writes them) in LISTEN state on ``port``."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            address, port_hex = fields[1].split(":")
            if int(port_hex, 16) == port and fields[3] == "0A":
                found.add(address)
    return found


def test_serve_runs_one_grpc_server_on_loopback_only(free_tcp_port: int, tmp_path: Path) -> None:
    spec = parse_rerun_spec(f"serve:{free_tcp_port}")
    service = start_rerun_service(spec, log_path=tmp_path / "rerun.log")
    try:
        assert _listening_addresses(free_tcp_port) == {"0100007F"}  # 127.0.0.1, nothing else
        with pytest.raises(RerunError, match=f"port {free_tcp_port} on 127.0.0.1 is already in use"):
            start_rerun_service(spec)
        # A viewer already on the port is reused by spawn rather than started twice.
        reused = start_rerun_service(RerunSpec("spawn", port=free_tcp_port))
        assert reused is not None and reused.pid is None
        with SceneLogger(spec, recording_id="live", process_name="641") as logger:
            logger.log_metrics(
                "641", frame=0, t_sim_ns=0, bytes_by_sender={"-1": 1.0}, latency_ms_by_sender={}
            )
    finally:
        service.stop()
    assert service.process.poll() is not None
    assert _listening_addresses(free_tcp_port) == set()


def test_rerun_env_turns_analytics_off_unless_asked() -> None:
    assert viz.rerun_env(telemetry=False)["CI"] == "1"
    assert "FORCE_RERUN_ANALYTICS" not in viz.rerun_env(telemetry=False)


def test_view_prints_the_viewer_command_with_its_environment(saved_scene: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["view", str(saved_scene.parent), "--print-command"]) == 0
    line = capsys.readouterr().out.strip()
    assert line == "CI=1 TELEMETRY_ENABLED=false " + shlex.join(
        [str(viz.rerun_executable()), str(saved_scene), "--bind", "127.0.0.1"])
    assert cli_main(["view", str(saved_scene), "--print-command", "--telemetry"]) == 0
    assert capsys.readouterr().out.split()[0] == str(viz.rerun_executable())  # analytics left to the user
    assert cli_main(["view", str(saved_scene), "--print-command", "--web", "9095"]) == 0
    assert "--serve-web --web-viewer-port 9095" in capsys.readouterr().out


def test_view_without_a_display_says_what_works(saved_scene: Path, monkeypatch, capsys) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert cli_main(["view", str(saved_scene.parent)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("vogs-cp view: error: no display here") and "\n" not in err
    assert "--web" in err and "--print-command" in err


def test_view_web_serves_on_loopback_only_and_the_recording_loads(saved_scene: Path, tmp_path: Path) -> None:
    """`vogs-cp view --web` as a user runs it: its servers listen on 127.0.0.1 alone, and a client that
    connects to its gRPC server receives the whole recording."""
    from vogs_cp.broker.zenoh_config import free_port

    web, grpc, client_port = free_port(), free_port(), free_port()
    proc = subprocess.Popen([sys.executable, "-m", "vogs_cp", "view", str(saved_scene.parent), "--web", str(web),
                             "--grpc-port", str(grpc)], env=child_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        first = proc.stdout.readline()
        assert f"open http://127.0.0.1:{web}?url=" in first, first
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not (_listening_addresses(web) and _listening_addresses(grpc)):
            time.sleep(0.1)
        loopback = {"0100007F", "00000000000000000000000001000000"}  # 127.0.0.1, ::1
        assert _listening_addresses(web) and _listening_addresses(web) <= loopback
        assert _listening_addresses(grpc) and _listening_addresses(grpc) <= loopback
        # a second rerun saves what the server streams; it finishes its file when the server goes away
        got = tmp_path / "got.rrd"
        client = subprocess.Popen([str(viz.rerun_executable()), f"rerun+http://127.0.0.1:{grpc}/proxy", "--save",
                                   str(got), "--bind", "127.0.0.1", "--port", str(client_port)],
                                  env=viz.rerun_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        sizes, deadline = [], time.monotonic() + 30
        while time.monotonic() < deadline and not (len(sizes) > 5 and sizes[-1] == sizes[-5] > 0):
            time.sleep(0.2)
            sizes.append(got.stat().st_size if got.exists() else 0)
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    try:
        assert client.wait(timeout=30) == 0
    finally:
        if client.poll() is None:
            client.kill()
            client.wait()
    sent = {(k[0], k[1]) for k in read_columns(saved_scene)}
    assert sent and {(k[0], k[1]) for k in read_columns(got)} >= sent


def test_view_of_a_run_without_recording_is_a_one_line_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli_main(["view", str(tmp_path), "--print-command"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"vogs-cp view: error: no Rerun recording at {tmp_path / 'scene.rrd'}")
