"""`vogs-cp run` end to end: the default scenario as live processes (oracle encoder)."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import pytest

from vogs_cp.agents.checkpoints import load_checkpoint

pytestmark = pytest.mark.integration

FRAMES = 5


def assert_ok(result):
    assert result.returncode == 0, result.report()


def test_an_oracle_run_of_the_default_scenario_says_its_stages_and_logs_every_frame_with_exact_sizes(runner):
    """The LiDAR oracle with zero-shot fusion (the runner's ORACLE models), not the default `auto` encoder:
    test_runtime.py's test_the_documented_default_runs_the_learned_encoder_and_fusion runs that one."""
    result = runner.run("--frames", str(FRAMES), quiet=False)
    assert_ok(result)
    for stage in ("starting the broker", "starting 3 agents", "every agent is ready"):
        assert stage in result.log, result.report()
    # --quiet keeps them off: test_virtual_clock_is_deterministic_with_loss_and_jitter's runs are quiet
    rows = result.rows()
    run = json.loads((result.out / "run.json").read_text())
    assert [r["frame"] for r in rows] == list(range(FRAMES))
    assert {r["ego"] for r in rows} == {run["ego"]}
    assert set(run["agents"]) >= {run["ego"]} and len(run["agents"]) >= 2

    sent = {(t["sender"], t["receiver"], t["frame"]): t for t in result.tx()}
    fused = [(row, e) for row in rows for e in row["rx"] if e["status"] == "fused"]
    assert fused, "no packet was fused"
    for row, entry in fused:
        tx = sent[(entry["sender"], row["ego"], row["frame"])]
        assert entry["bytes"] == tx["bytes"]
        assert entry["n_gaussians"] == tx["n_gaussians"]
    for row in rows:
        assert row["rx_bytes"] == sum(e["bytes"] for e in row["rx"] if e["status"] == "fused")
        assert row["n_gaussians_fused"] == row["n_gaussians_ego"] + sum(
            e["n_gaussians"] for e in row["rx"] if e["status"] == "fused")

    summary = result.summary()
    assert summary["iou"] >= summary["iou_single"]
    assert summary["frames"] == FRAMES
    assert summary["packets_by_status"]["fused"] == len(fused)
    assert "collaborative" in result.log and "real-time factor" in result.log
    if Path("/proc/self/stat").exists():  # the CPU each process spent per frame (Linux)
        cpu = summary["cpu_ms_per_frame"]
        assert set(cpu) == set(run["agents"]) | {"broker"}
        assert all(ms >= 0 for ms in cpu.values()) and cpu[run["ego"]] > 0
        assert "CPU per frame" in result.log
    assert summary["machine"]["cores"] >= 1 and summary["machine"]["cpu"]  # what the timings ran on
    # every sender left only after the broker's flush of its last frame (none timed out waiting for it)
    for agent in set(run["agents"]) - {run["ego"]}:
        assert "done:" in (log := (result.out / "logs" / f"{agent}.log").read_text())
        assert "no flush of its last frame" not in log


def test_budget_caps_the_bytes_of_each_frame(runner, cache_home):
    budget = 20_000
    result = runner.run("--frames", "4", "--budget", "20KB")
    assert_ok(result)
    rows = result.rows()
    for row in rows:
        received = sum(e["bytes"] for e in row["rx"] if e["status"] in ("fused", "late"))
        assert received <= budget
    # From frame 1 on, the ego regrants what a neighbour left unused (frame 0 is an equal split).
    for row in rows[1:]:
        received = sum(e["bytes"] for e in row["rx"] if e["status"] in ("fused", "late"))
        assert received >= 0.9 * budget, (received, row["rx"])


def test_dsrc_queues_and_ages_out_large_packets(runner):
    result = runner.run("--frames", "6", "--channel", "dsrc", "--queue-age", "300", "--codec", "f32")
    assert_ok(result)
    rows = result.rows()
    ego = rows[0]["ego"]
    entries = [e for row in rows for e in row["rx"]]
    # Each packet needs more airtime than a frame period at 6 Mbit/s (75 kB per 100 ms): the queue grows.
    assert max(e["bytes"] for e in entries) > 6e6 / 8 * 0.1
    statuses = {e["status"] for e in entries}
    assert "late" in statuses and "lost" in statuses, statuses
    assert any(e.get("reason") == "queue_age" for e in entries if e["status"] == "lost")
    frames = [r for r in result.links() if r.get("kind") == "frame" and r["receiver"] == ego]
    broker_lost = sum(r["lost_loss"] + r["lost_queue_age"] + r["lost_range"] for r in frames)
    broker_delivered = sum(r["packets_delivered"] for r in frames)
    assert broker_lost == sum(1 for e in entries if e["status"] == "lost")
    assert broker_delivered == sum(1 for e in entries if e["status"] in ("fused", "late", "rejected"))
    assert result.summary()["packets_by_status"]["lost"] == broker_lost


def test_killed_sender_leaves_and_the_ego_goes_on(runner):
    proc, out = runner.start("--frames", "12", "--clock", "virtual", name="kill")
    deadline = time.monotonic() + 180
    victim = None
    while time.monotonic() < deadline and proc.poll() is None:
        rows_path = out / "frames.jsonl"
        if (out / "run.json").exists() and rows_path.exists() and len(rows_path.read_text().splitlines()) >= 3:
            run = json.loads((out / "run.json").read_text())
            victim = next(cav for cav in run["agents"] if cav not in run["egos"])
            os.kill(run["agents"][victim], signal.SIGKILL)
            break
        time.sleep(0.1)
    assert victim is not None, "the run never reached frame 3"
    proc.wait(timeout=240)
    log = (runner.tmp_path / "kill.log").read_text()
    assert proc.returncode == 0, log[-4000:]
    rows = [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines()]
    assert [r["frame"] for r in rows] == list(range(12))
    # from its death on, the victim's entry says it is missing because it departed
    statuses = [next((e["status"], e.get("reason")) for e in r["rx"] if e["sender"] == victim) for r in rows]
    killed_at = next(i for i, s in enumerate(statuses) if s[0] != "fused")
    assert killed_at >= 2 and all(s == ("missing", "departed") for s in statuses[killed_at + 1:]), statuses
    summary = json.loads((out / "summary.json").read_text())
    assert victim in summary["departed_agents"]


def _strip_wall(rows):
    return [{k: v for k, v in row.items() if not (k.endswith("_wall_ms") or k.endswith("_wall_s"))} for row in rows]


def test_virtual_clock_is_deterministic_with_loss_and_jitter(runner):
    args = ("--frames", "4", "--loss", "0.3", "--jitter", "20", "--latency", "40", "--seed", "7")
    first = runner.run(*args, name="first")
    second = runner.run(*args, name="second")
    assert_ok(first)
    assert_ok(second)
    assert _strip_wall(first.rows()) == _strip_wall(second.rows())
    assert "starting the broker" not in first.log and "every agent is ready" not in first.log  # --quiet


def test_realtime_clock_measures_latency_on_the_wall_clock(runner):
    anchors = str(load_checkpoint(None)["encoder_config"]["num_gaussians"])  # all of them: the whole-set path
    result = runner.run("--frames", "3", "--clock", "realtime", "--speed", "0.2", "--max-gaussians", anchors,
                        "--latency-compensation", name="realtime")
    assert_ok(result)
    rows = result.rows()
    assert [r["frame"] for r in rows] == [0, 1, 2]
    arrived = [e for r in rows for e in r["rx"] if e["latency_ms"] is not None]
    assert arrived and all(e["latency_ms"] > 0 for e in arrived)
    for e in arrived:  # the deadline (100 ms of simulated time) decides fused against late
        assert (e["status"] == "late") == (e["latency_ms"] > 100.0)
    assert result.summary()["config"]["clock"] == "realtime"


def test_sigint_stops_every_process(runner):
    proc, out = runner.start("--frames", "20", name="interrupted")
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and not (out / "frames.jsonl").exists():
        assert proc.poll() is None, (runner.tmp_path / "interrupted.log").read_text()[-3000:]
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=60) == 130
    assert runner.leftover_pids(out) == []
    summary = json.loads((out / "summary.json").read_text())  # written on this exit path too
    assert summary["complete"] is False and summary["reason"].startswith("interrupted")
    assert summary["rows"] == len((out / "frames.jsonl").read_text().splitlines())


def test_numpy_tagged_yaml_runs_end_to_end_like_plain_yaml(runner, cache_home, tmp_path):
    """A copy of the default scenario whose frame YAMLs carry OpenCDA's numpy tags (the 2 frames of the run:
    all 60 took 6 s to write; tests/scenarios/test_scenarios_numpy_yaml.py reads every frame) runs, and its
    summary equals the plain copy's (wall times and paths aside)."""
    import importlib.util
    import shutil

    from vogs_cp.scenarios import default_scenario

    spec = importlib.util.spec_from_file_location("numpy_yaml", Path(__file__).parents[1] / "scenarios" / "numpy_yaml.py")
    numpy_yaml = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(numpy_yaml)
    plain = tmp_path / "plain"
    shutil.copytree(default_scenario(cache_dir=cache_home / "vogs-cp"), plain)
    tagged = tmp_path / "tagged"
    shutil.copytree(plain, tagged)
    assert numpy_yaml.rewrite_numpy_tagged(tagged, numpy_module="numpy.core.multiarray", first=2) > 0
    firsts = {}  # each CAV's first frame
    for path in numpy_yaml.frame_yamls(tagged):
        firsts[path.parent] = min(firsts.get(path.parent, path), path, key=lambda p: int(p.stem))
    assert all("!!python/object/apply:numpy.core.multiarray" in p.read_text() for p in firsts.values())
    results = [runner.run("--frames", "2", "--data", str(root), name=f"run-{root.name}") for root in (plain, tagged)]
    for result in results:
        assert_ok(result)
    wall = {"run_id", "wall_s", "frames_wall_s", "realtime_factor", "cpu_ms_per_frame", "config", "resolved"}
    first, second = ({k: v for k, v in r.summary().items() if k not in wall} for r in results)
    assert first == second
    assert _strip_wall(results[0].rows()) == _strip_wall(results[1].rows())
