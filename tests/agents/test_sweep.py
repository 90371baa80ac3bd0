"""`vogs-cp sweep`: axis parsing, grid expansion and slugs, resumability, the report, and a real 2 x 2 sweep.

The real sweep runs on a tiny generated town (2 CAVs, 2 frames) so the test folder stays fast; the
first invocation is interrupted with SIGINT after one point has finished and the second resumes it.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from vogs_cp import cli
from vogs_cp.agents.config import RunConfig, add_run_arguments, config_from_args
from vogs_cp.agents.records import RunSummary
from vogs_cp.agents.tools.report import markdown_table, point_row, write_markdown, write_report
from vogs_cp.agents.tools.sweep import (
    AXES,
    AXES_BY_NAME,
    PointOutcome,
    SweepError,
    expand_grid,
    finished_summary,
    parse_axis,
    point_argv,
    point_slug,
    run_sweep,
)

SWEEP_TIMEOUT_S = 240.0
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


# --- axes -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("axis", "text", "expected"),
    [("budgets", "20KB,300KB,none", (20_000, 300_000, None)),
     ("budgets", "20KiB, 1MB", (20_480, 1_000_000)),
     ("codecs", "f32,f16,compact", ("f32", "f16", "compact")),
     ("gaussians", "6400,25600", (6400, 25600)),
     ("rates", "6M,27Mbps,1e6,500kbit/s", (6e6, 27e6, 1e6, 5e5)),
     ("latencies", "0,50,100.5", (0.0, 50.0, 100.5)),
     ("pose_noise", "0,0.2,0.2:0.5", ((0.0, 0.0), (0.2, 0.2), (0.2, 0.5))),
     ("agents", "2,3", (2, 3))],
)
def test_parse_axis(axis, text, expected):
    assert parse_axis(axis, text) == expected


@pytest.mark.parametrize(
    ("axis", "text", "message"),
    [("budgets", "20KB,lots", "--budgets"), ("budgets", "20KB,20000", "--budgets: '20000' repeats '20KB'"),
     ("codecs", "f32,f64", "--codecs: 'f64' is not one of f32, f16, compact"), ("codecs", "f32,,f16", "--codecs"),
     ("gaussians", "6400,lots", "--gaussians"), ("gaussians", "0", "--gaussians must be at least 1, got 0"),
     ("rates", "fast", "--rates"), ("rates", "0", "--rates"), ("latencies", "-5", "--latencies"),
     ("latencies", "nan", "--latencies"), ("pose_noise", "0.1:0.2:0.3", "--pose-noise"),
     ("pose_noise", "-0.2", "--pose-noise"), ("agents", "two", "--agents"), ("agents", "", "--agents")],
)
def test_bad_axis_values_name_the_flag(axis, text, message):
    with pytest.raises(SweepError, match=re.escape(message)):
        parse_axis(axis, text)


# --- grid -------------------------------------------------------------------------------------------------


def test_slugs_read_the_values():
    values = (("budgets", 20_000), ("codecs", "f16"), ("rates", 6e6), ("latencies", 50.0),
              ("pose_noise", (0.2, 0.5)), ("agents", 2))
    assert point_slug(values) == "budget-20KB_codec-f16_rate-6Mbps_latency-50ms_pose-0.2m0.5deg_agents-2"
    assert point_slug((("budgets", None), ("latencies", 12.5), ("pose_noise", (0.2, 0.2)))) == \
        "budget-none_latency-12.5ms_pose-0.2"
    assert point_slug((("budgets", 20_480), ("budgets", 1234))) == "budget-20KiB_budget-1234B"
    assert point_slug(()) == "base"


def test_grid_is_the_product_in_axis_order(tmp_path):
    base = RunConfig(frames=3, channel="dsrc", seed=4)
    # given out of order: expansion follows AXES (budgets, codecs, ..., latencies), the last varying fastest
    axes = {"latencies": (0.0, 100.0), "budgets": (20_000, None), "codecs": ("f32", "compact")}
    points = expand_grid(base, axes, out=tmp_path)
    assert len(points) == 8
    assert [p.values for p in points[:3]] == [
        (("budgets", 20_000), ("codecs", "f32"), ("latencies", 0.0)),
        (("budgets", 20_000), ("codecs", "f32"), ("latencies", 100.0)),
        (("budgets", 20_000), ("codecs", "compact"), ("latencies", 0.0)),
    ]
    assert len({p.slug for p in points}) == 8
    for point in points:
        assert re.fullmatch(r"[A-Za-z0-9._-]+", point.slug)
        config = point.config
        assert (config.budget, config.codec, config.latency_ms) == tuple(v for _, v in point.values)
        assert (config.frames, config.channel, config.seed) == (3, "dsrc", 4)
        assert config.out == str(tmp_path / "points" / point.slug)
        assert config.rerun == "none"


def test_pose_noise_and_agents_set_their_fields(tmp_path):
    points = expand_grid(RunConfig(), {"pose_noise": ((0.0, 0.0), (0.5, 1.0)), "agents": (2, 3)}, out=tmp_path)
    assert [(p.config.pose_noise, p.config.cavs) for p in points] == [
        ((0.0, 0.0), 2), ((0.0, 0.0), 3), ((0.5, 1.0), 2), ((0.5, 1.0), 3)]
    assert expand_grid(RunConfig(), {}, out=tmp_path)[0].slug == "base"


def test_unknown_or_empty_axis_is_an_error(tmp_path):
    with pytest.raises(SweepError, match="unknown sweep axes speed"):
        expand_grid(RunConfig(), {"speed": (1.0,)}, out=tmp_path)
    with pytest.raises(SweepError, match="--codecs: no values"):
        expand_grid(RunConfig(), {"codecs": ()}, out=tmp_path)


def test_point_argv_rebuilds_the_point_config(tmp_path):
    """Resuming compares summary.json's config with the point's: the child must rebuild it exactly."""
    base = RunConfig(frames=2, cavs=2, channel="cv2x", shared_medium=True, seed=9)
    axes = {"budgets": (20_000, None), "rates": (6e6,), "latencies": (12.5,), "pose_noise": ((0.2, 0.5),)}
    for point in expand_grid(base, axes, out=tmp_path):
        argv = point_argv(point)
        assert argv[:4] == [sys.executable, "-m", "vogs_cp", "run"]
        parser = argparse.ArgumentParser()
        add_run_arguments(parser)
        parser.add_argument("--quiet", action="store_true")
        parser.add_argument("--log-level")
        assert config_from_args(parser.parse_args(argv[4:])) == point.config


def made_up_summary(config: dict, **fields) -> RunSummary:
    """A whole summary.json record with made-up figures (``fields`` override them)."""
    values = dict(
        run_id="r0", config=config, resolved={"scenario": "s", "default_data": True}, versions={}, seed=0,
        encoder="learned", fusion="learned", vision_only=True, frames=2, rows=2, iou=50.0, miou=40.0,
        iou_single=30.0, miou_single=20.0, per_class={}, per_class_single={}, bev={}, absent_classes=[],
        packets_by_status={"fused": 4, "late": 1, "lost": 0, "rejected": 0, "out_of_range": 0},
        rejected_by_reason={}, lost_by_reason={}, mean_bytes_per_message=250_000.0,
        mean_gaussians_per_message=1000.0, departed_agents=[], skipped_frames={}, device="cpu", warnings=[],
        egos={}, wall_s=1.0, frames_wall_s=0.4, complete=True, reason=None, dropped_by_reason={},
        dropped_by_process={},
        realtime_factor=0.5)
    return RunSummary(**{**values, **fields})


def _write_summary(point, config: dict, **fields) -> None:
    out = Path(point.config.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(made_up_summary(config, **fields).to_json()))


def test_a_point_is_finished_only_with_its_own_config(tmp_path):
    point, other = expand_grid(RunConfig(frames=2), {"codecs": ("f32", "f16")}, out=tmp_path)
    assert finished_summary(point) is None
    _write_summary(point, point.config.to_json(), miou=40.0)
    assert finished_summary(point).miou == 40.0
    # a moved sweep folder still resumes: out and rerun do not change what a run measures
    _write_summary(point, dict(point.config.to_json(), out="/elsewhere", rerun="save"), miou=41.0)
    assert finished_summary(point).miou == 41.0
    _write_summary(point, other.config.to_json(), miou=42.0)
    assert finished_summary(point) is None
    # a run stopped early (Ctrl-C, a failure) leaves a summary too: not finished, it runs again
    _write_summary(point, point.config.to_json(), miou=None, complete=False, reason="interrupted (Ctrl-C or SIGTERM)")
    assert finished_summary(point) is None
    _write_summary(point, dict(point.config.to_json(), frames=3))
    assert finished_summary(point) is None
    (Path(point.config.out) / "summary.json").write_text("{not json")
    assert finished_summary(point) is None
    (Path(point.config.out) / "summary.json").write_text(json.dumps({"config": point.config.to_json()}))
    assert finished_summary(point) is None  # a summary that lacks its figures is no finished run


# --- report (from made-up summaries) -----------------------------------------------------------------------


def _summary(point, *, miou: float, mb: float, **fields) -> RunSummary:
    return made_up_summary(point.config.to_json(), iou=miou + 10, miou=miou, mean_bytes_per_message=mb * 1e6,
                           **fields)


def test_report_rows_table_and_only_the_swept_plots(tmp_path):
    axes = {"codecs": ("f32", "f16"), "latencies": (50.0,)}
    f32, f16 = expand_grid(RunConfig(), axes, out=tmp_path)
    outcomes = [PointOutcome(f32, "ran", _summary(f32, miou=40.0, mb=0.25), tmp_path / "a.log"),
                PointOutcome(f16, "failed", None, tmp_path / "b.log", returncode=1)]
    row = point_row(outcomes[0])
    assert row["point"] == "codec-f32_latency-50ms"
    assert (row["codec"], row["latency_ms"], row["status"]) == ("f32", 50.0, "ok")
    assert (row["miou"], row["mb_per_message"], row["packets_fused"], row["packets_late"]) == (40.0, 0.25, 4, 1)
    failed = point_row(outcomes[1])
    assert failed["status"] == "failed" and failed["miou"] == "" and failed["mb_per_message"] == ""

    table = markdown_table(outcomes).splitlines()
    assert len(table) == 4
    assert table[0].startswith("| codec | latency (ms) | MB / message |")
    assert table[2].split(" | ")[:5] == ["| f32", "50", "0.2500", "1000", "50.00"]
    assert "failed" in table[3]
    assert "gain kept" not in table[0]  # no budget axis: nothing to compare with an unbudgeted run

    files = write_report(outcomes, out=tmp_path, axes=axes)
    assert [f.name for f in files] == ["sweep.csv", "sweep.md", "miou_vs_mb.png"]  # one latency: no latency plot
    assert (tmp_path / "miou_vs_mb.png").read_bytes()[:8] == PNG_MAGIC
    with open(tmp_path / "sweep.csv") as handle:
        assert [r["status"] for r in csv.DictReader(handle)] == ["ok", "failed"]
    assert "1 point(s) failed" in (tmp_path / "sweep.md").read_text()


# --- command line ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("argv", "message"),
    [(["--codecs", "f64"], "--codecs"), (["--budgets", "20KB,big"], "--budgets"), (["--jobs", "0"], "--jobs"),
     (["--frames", "x"], "--frames"), (["--latencies", "0,-1"], "--latencies")],
)
def test_cli_bad_values_are_one_line_naming_the_flag(tmp_path, capsys, argv, message):
    assert cli.main(["sweep", "--out", str(tmp_path / "s"), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("vogs-cp sweep: error:") and message in err and "\n" not in err
    assert not (tmp_path / "s").exists()


def test_cli_does_not_read_budget_as_budgets(tmp_path):
    with pytest.raises(SystemExit) as exc:
        cli.main(["sweep", "--out", str(tmp_path), "--budget", "20KB"])
    assert exc.value.code == 2


# --- a real sweep ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_town(tmp_path_factory) -> Path:
    from vogs_cp.scenarios.synth.generate import generate_town

    root = tmp_path_factory.mktemp("tiny-town")
    generate_town(root, seed=3, n_cavs=2, n_frames=2, splits={"test": 1}, image_size=(64, 48), progress=False,
                  workers=1)
    return root


def test_cli_rejects_more_agents_than_the_scenario_has(tmp_path, capsys, tiny_town):
    assert cli.main(["sweep", "--out", str(tmp_path), "--data", str(tiny_town), "--agents", "2,3"]) == 2
    assert "--agents: 3 is more than the 2 CAVs" in capsys.readouterr().err


def test_failed_points_are_reported_and_the_sweep_goes_on(tmp_path, tiny_town, caplog):
    """Both points fail fast (no such scenario): each is tried, reported with its log tail, and listed as failed."""
    base = RunConfig(data=str(tiny_town), scenario="nowhere", frames=1)
    points = expand_grid(base, {"codecs": ("f32", "f16")}, out=tmp_path)
    with caplog.at_level("WARNING", logger="vogs_cp.agents.tools.sweep"):
        outcomes = run_sweep(points, out=tmp_path, jobs=1, progress=False,
                             env=dict(os.environ, XDG_CACHE_HOME=str(tmp_path / "cache")))
    assert [o.status for o in outcomes] == ["failed", "failed"]
    for outcome in outcomes:
        assert outcome.returncode == 2 and "no scenario 'nowhere'" in outcome.log_tail
        assert f"sweep point {outcome.point.slug} failed (exit code 2)" in caplog.text
    assert [e["event"] for e in _events(tmp_path)] == ["start", "failed", "start", "failed"]
    write_report(outcomes, out=tmp_path, axes={"codecs": ("f32", "f16")})
    assert "All 2 points failed." in (tmp_path / "sweep.md").read_text()


def _events(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "sweep.jsonl").read_text().splitlines() if line]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def _started_pids(out: Path) -> list[int]:
    pids = [e["pid"] for e in _events(out) if e["event"] == "start"]
    for run_json in out.glob("points/*/run.json"):
        run = json.loads(run_json.read_text())
        pids += [*run["agents"].values(), run["broker_pid"]]
    return pids


def _wait_for_event(proc: subprocess.Popen, out: Path, event: str) -> None:
    deadline = time.monotonic() + SWEEP_TIMEOUT_S
    while time.monotonic() < deadline and proc.poll() is None:
        if (out / "sweep.jsonl").exists() and any(e["event"] == event for e in _events(out)):
            return
        time.sleep(0.5)
    pytest.fail(f"no {event!r} event in {out / 'sweep.jsonl'} (sweep exit code {proc.poll()})")


def test_real_sweep_interrupted_then_resumed(tmp_path, tiny_town, zenoh_shm_guard):
    out = tmp_path / "sweep"
    # The LiDAR oracle and stacking: the sweep machinery is the subject, and the learned models' start-up
    # in each of the four points doubled the test's time.
    config = tmp_path / "oracle.toml"
    config.write_text('[run]\nencoder = "oracle"\nfusion = "zero-shot"\n')
    argv = [sys.executable, "-m", "vogs_cp", "sweep", "--out", str(out), "--data", str(tiny_town),
            "--codecs", "f32,compact", "--latencies", "0,150", "--agents", "2", "--frames", "2", "--jobs", "2",
            "--config", str(config), "--quiet"]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1", XDG_CACHE_HOME=str(tmp_path / "cache"))
    procs = []
    try:
        with open(tmp_path / "first.log", "wb") as log:
            first = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=env)
        procs.append(first)
        _wait_for_event(first, out, "ran")
        first.send_signal(signal.SIGINT)
        assert first.wait(timeout=60) == 130, (tmp_path / "first.log").read_text()
        leftover = [p for p in _started_pids(out) if _alive(p)]
        assert not leftover, f"processes left running after Ctrl-C: {leftover}"
        # a run that got SIGINT after writing its complete summary is finished too; one stopped before
        # (its summary says complete false) runs again
        done_first = {p.parent.name for p in out.glob("points/*/summary.json")
                      if json.loads(p.read_text())["complete"]}
        assert {e["slug"] for e in _events(out) if e["event"] == "ran"} <= done_first
        assert len(done_first) < 4
        summaries = {s: (out / "points" / s / "summary.json").stat().st_mtime_ns for s in done_first}

        second = subprocess.run(argv, capture_output=True, text=True, env=env, timeout=SWEEP_TIMEOUT_S)
        assert second.returncode == 0, second.stdout + second.stderr
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    events = _events(out)
    invocations = list(dict.fromkeys(e["invocation"] for e in events))
    assert len(invocations) == 2
    later = [e for e in events if e["invocation"] == invocations[1]]
    all_slugs = {"codec-f32_latency-0ms_agents-2", "codec-f32_latency-150ms_agents-2",
                 "codec-compact_latency-0ms_agents-2", "codec-compact_latency-150ms_agents-2"}
    assert {e["slug"] for e in later if e["event"] == "reused"} == done_first
    assert {e["slug"] for e in later if e["event"] == "ran"} == all_slugs - done_first
    assert not [e for e in events if e["event"] == "failed"]
    assert {s: (out / "points" / s / "summary.json").stat().st_mtime_ns for s in done_first} == summaries
    assert "4 points: " in second.stdout and "0 failed" in second.stdout

    with open(out / "sweep.csv") as handle:
        rows = {r["point"]: r for r in csv.DictReader(handle)}
    assert set(rows) == all_slugs
    for slug, row in rows.items():
        summary = json.loads((out / "points" / slug / "summary.json").read_text())
        assert row["status"] == "ok"
        assert f"codec-{row['codec']}_latency-{float(row['latency_ms']):g}ms_agents-{row['agents']}" == slug
        assert float(row["miou"]) == pytest.approx(summary["miou"])
        assert float(row["mb_per_message"]) == pytest.approx(summary["mean_bytes_per_message"] / 1e6)
        assert summary["config"]["codec"] == row["codec"] and summary["config"]["latency_ms"] == float(row["latency_ms"])
        fused, late = int(row["packets_fused"]), int(row["packets_late"])
        if float(row["latency_ms"]) > 100.0:  # past the 100 ms deadline: nothing fused, the ego is alone
            assert fused == 0 and late > 0
            assert float(row["miou"]) == pytest.approx(float(row["miou_single"]))
        else:
            assert fused > 0 and late == 0
    for latency in ("0", "150"):
        f32 = float(rows[f"codec-f32_latency-{latency}ms_agents-2"]["mb_per_message"])
        compact = float(rows[f"codec-compact_latency-{latency}ms_agents-2"]["mb_per_message"])
        assert 0 < compact < f32 / 3

    table = (out / "sweep.md").read_text().splitlines()
    assert table[0].startswith("Made by `vogs-cp sweep --codecs f32,compact --latencies 0,150 --agents 2 --frames 2")
    data_rows = [line for line in table if line.startswith("| f32") or line.startswith("| compact")]
    assert len(data_rows) == 4
    for line in data_rows:
        cells = [c.strip() for c in line.strip("|").split("|")]
        row = rows[f"codec-{cells[0]}_latency-{cells[1]}ms_agents-{cells[2]}"]
        assert cells[6] == f"{float(row['miou']):.2f}" and cells[3] == f"{float(row['mb_per_message']):.4f}"
    for name in ("miou_vs_mb.png", "miou_vs_latency.png"):
        data = (out / name).read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 5000
    assert not (out / "miou_vs_pose_noise.png").exists()
    assert not zenoh_shm_guard.new_files(), "the sweep left /dev/shm/*.zenoh files behind"


def test_markdown_names_the_encoder_the_run_resolved_not_auto(tmp_path):
    (point,) = expand_grid(RunConfig(), {"codecs": ("f32",)}, out=tmp_path)
    summary = _summary(point, miou=40.0, mb=0.25, encoder="oracle", fusion="zero-shot")
    assert summary.config["encoder"] == "auto"
    text = write_markdown([PointOutcome(point, "ran", summary, tmp_path / "a.log")], tmp_path / "s.md").read_text()
    assert "encoder `oracle`" in text and "fusion `zero-shot`" in text and "not vision-only" in text


def test_cli_refuses_more_gaussians_than_the_learned_encoder_makes(tmp_path, capsys, shipped_checkpoint_path):
    from vogs_cp.agents.checkpoints import load_checkpoint

    anchors = load_checkpoint(None)["encoder_config"]["num_gaussians"]
    run_file = tmp_path / "learned.toml"
    run_file.write_text('[run]\nencoder = "learned"\n')
    argv = ["sweep", "--out", str(tmp_path / "s"), "--config", str(run_file), "--gaussians", f"1600,{anchors * 4}"]
    assert cli.main(argv) == 2
    assert f"{anchors * 4} is more than the {anchors} Gaussians" in capsys.readouterr().err


def _fake_point_files(point, *, correct: int, wrong: int, bytes_per_message: int) -> RunSummary:
    """A point folder with an ego part (metric state of `correct` road voxels right, `wrong` wrong) and rows."""
    import torch

    from vogs_cp.agents.records import (
        FRAMES_FILE,
        EgoPart,
        FrameRow,
        RxEntry,
        RxTotals,
        Scores,
        append_line,
        write_ego_part,
    )
    from vogs_cp_core.metrics import OccupancyMetric

    out = Path(point.config.out)
    out.mkdir(parents=True, exist_ok=True)
    gt = torch.full((4, 4, 2), 13, dtype=torch.uint8)
    gt.view(-1)[: correct + wrong] = 5
    pred = gt.clone()
    pred.view(-1)[correct: correct + wrong] = 13
    collab, single = OccupancyMetric(), OccupancyMetric()
    collab.update(pred, gt)
    single.update(torch.full_like(gt, 13), gt)
    entry = RxEntry("1", bytes_per_message, 10, 0.0, "fused")
    row = FrameRow(frame=0, t_capture_ns=0, ego="0", timestamp="0", status="scored", encoder="learned",
                   fusion="learned", vision_only=True, rx=(entry,), rx_bytes=bytes_per_message, n_gaussians_ego=1,
                   n_gaussians_fused=11, iou=None, miou=None, iou_single=None, miou_single=None, iou_ego_gt=None,
                   miou_ego_gt=None, encode_wall_ms=0, own_splat_wall_ms=0, decode_wall_ms=0, fuse_wall_ms=0,
                   splat_wall_ms=0, score_wall_ms=0, start_lag_wall_ms=0)
    append_line(out / FRAMES_FILE, row)
    fields = EgoPart.fields_of(Scores.of(collab.compute()), Scores.of(single.compute()), RxTotals.of_rows([row]))
    write_ego_part(out, EgoPart(**fields, ego="0", iou_ego_gt=None, miou_ego_gt=None,
                                metric_state={"collab": collab.state_dict(), "single": single.state_dict()}))
    return made_up_summary(point.config.to_json(), miou=collab.compute()["miou"], miou_single=0.0,
                           mean_bytes_per_message=float(bytes_per_message), frames=1)


def test_scenarios_accumulate_exactly_and_budgets_compare_with_no_budget(tmp_path):
    from vogs_cp.agents.tools.report import accumulate_scenarios, against_unbudgeted

    axes = {"budgets": (20_000, None), "scenarios": ("a", "b")}
    points = expand_grid(RunConfig(), axes, out=tmp_path)
    figures = {("a", 20_000): (6, 2, 1000), ("b", 20_000): (2, 6, 3000), ("a", None): (8, 0, 4000),
               ("b", None): (8, 0, 8000)}
    outcomes = []
    for p in points:
        correct, wrong, size = figures[(p.value("scenarios"), p.value("budgets"))]
        summary = _fake_point_files(p, correct=correct, wrong=wrong, bytes_per_message=size)
        outcomes.append(PointOutcome(p, "ran", summary, tmp_path / "x.log"))
    merged = {o.point.value("budgets"): o for o in accumulate_scenarios(outcomes)}
    # budget 20 kB over both scenarios: 8 of 16 road voxels right -> IoU 50 %; messages of 1000 and 3000 bytes
    assert merged[20_000].summary.miou == pytest.approx(50.0)
    assert merged[20_000].summary.mean_bytes_per_message == pytest.approx(2000.0)
    assert merged[None].summary.miou == pytest.approx(100.0) and merged[None].summary.frames == 2
    shares = against_unbudgeted(list(merged.values()))
    volume, gain = shares[merged[20_000].point.slug]
    assert volume == pytest.approx(2000 / 6000) and gain == pytest.approx(0.5)
    assert shares[merged[None].point.slug] == pytest.approx((1.0, 1.0))
    table = markdown_table(list(merged.values())).splitlines()
    assert table[0].endswith("| volume vs no budget | gain kept |")
    assert table[2].endswith("| 33.3 % | 50.0 % |")


def test_precisions_other_than_full_run_for_compact_only(tmp_path):
    points = expand_grid(RunConfig(), {"codecs": ("f32", "compact"), "precisions": ("full", "coarse")}, out=tmp_path)
    assert [(p.value("codecs"), p.value("precisions")) for p in points] == [
        ("f32", "full"), ("compact", "full"), ("compact", "coarse")]
    assert points[-1].slug == "codec-compact_precision-coarse" and points[-1].config.precision == "coarse"
    with pytest.raises(SweepError, match="needs --codecs compact"):
        expand_grid(RunConfig(), {"codecs": ("f32",), "precisions": ("coarse",)}, out=tmp_path)


def test_points_without_a_budget_run_once_whatever_the_selection(tmp_path):
    points = expand_grid(RunConfig(), {"budgets": (20_000, None), "selections": ("confidence", "lacks")}, out=tmp_path)
    assert [(p.value("budgets"), p.value("selections")) for p in points] == [
        (20_000, "confidence"), (20_000, "lacks"), (None, "confidence")]


@pytest.mark.parametrize(("axis", "field", "bad"), [
    ("codecs", "codec", "f64"), ("precisions", "precision", "fine"), ("gaussians", "max_gaussians", "0"),
    ("gaussians", "max_gaussians", "many"), ("rates", "rate_bps", "0"), ("rates", "rate_bps", "fast"),
    ("latencies", "latency_ms", "-5"), ("latencies", "latency_ms", "nan"), ("pose_noise", "pose_noise", "-0.2"),
    ("agents", "cavs", "0"), ("selections", "selection", "best"), ("budgets", "budget", "lots"),
])
def test_a_value_the_run_refuses_the_sweep_refuses_with_the_same_words(axis, field, bad):
    """Every axis reads its values through the run's own table (agents/config.py SETTINGS and FIELD_CHECKS)."""
    from vogs_cp.agents.config import SETTINGS_BY_FIELD, ConfigError, read_setting

    with pytest.raises(ConfigError) as run_error:
        read_setting(field, bad)
    with pytest.raises(SweepError) as sweep_error:
        parse_axis(axis, bad)
    flag = AXES_BY_NAME[axis].flag
    assert str(sweep_error.value) == str(run_error.value).replace(SETTINGS_BY_FIELD[field].flag, flag, 1)


def test_every_axis_of_a_run_setting_parses_through_the_runs_table():
    for axis in AXES:
        if axis.field != "scenario":
            assert getattr(axis.parse, "__qualname__", "").startswith(("_run_value", "_parse_budget")), axis.name
