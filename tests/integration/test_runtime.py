"""The vehicle runtime as users run it: the documented default (learned encoder and fusion), the real-time
clock skipping stale frames instead of drifting, and the device flag."""

from __future__ import annotations

import textwrap

import pytest
import torch

pytestmark = pytest.mark.integration

SLOW_CAV_ENV = "VOGS_CP_TEST_SLOW_CAV"  # read by this test's sitecustomize only, never by the product


def assert_ok(result):
    assert result.returncode == 0, result.report()


def slow_encoder_hook(folder, *, delay_s: float):
    """A sitecustomize.py that makes one agent's encoder sleep: Python imports it at start-up in every child
    process whose PYTHONPATH holds ``folder``; it acts only in the agent named by VOGS_CP_TEST_SLOW_CAV."""
    (folder / "sitecustomize.py").write_text(textwrap.dedent(f"""
        import os, sys, time
        if "agent" in sys.argv and os.environ.get("{SLOW_CAV_ENV}") in sys.argv:
            from vogs_cp.agents.runtime import models
            fast = models.OracleEncoder.encode
            def slow(self, frame):
                time.sleep({delay_s})
                return fast(self, frame)
            models.OracleEncoder.encode = slow
    """))
    return {"PYTHONPATH": str(folder)}


def test_realtime_clock_skips_stale_frames_instead_of_drifting(runner, tmp_path, cache_home):
    """One sender encodes 2.5 frame periods per frame: it skips to the newest captured frame each time, so it
    starts every frame it works on within one period of its capture, and its skips are counted."""
    from vogs_cp.scenarios import default_scenario, open_dataset

    period_ms = 100.0 / 0.5  # --speed 0.5
    scenario = open_dataset(default_scenario(cache_dir=cache_home / "vogs-cp")).scenarios[0]
    sender = next(c for c in scenario.cav_ids if c != scenario.ego_id)  # the run's ego is the scenario's
    env = slow_encoder_hook(tmp_path, delay_s=2.5 * period_ms / 1000)
    result = runner.run("--frames", "12", "--clock", "realtime", "--speed", "0.5", name="slow",
                        env={**env, SLOW_CAV_ENV: sender})
    assert_ok(result)
    rows, tx, summary = result.rows(), result.tx(), result.summary()
    assert summary["resolved"]["egos"] == [scenario.ego_id] and sender in summary["resolved"]["cavs"]
    assert [r["frame"] for r in rows] == list(range(12)), "the ego writes a row for every frame, in order"
    mine = [t for t in tx if t["sender"] == sender]
    skipped = sorted({t["frame"] for t in mine if t["status"] == "skipped"})
    worked = sorted({t["frame"] for t in mine if t["status"] == "sent"})
    assert len(skipped) >= 4 and worked, (skipped, worked)
    assert set(skipped).isdisjoint(worked) and set(skipped) | set(worked) <= set(range(12))
    assert summary["skipped_frames"][sender] == len(skipped)
    for t in mine:
        if t["frame"] == 11:
            continue  # the last frame is the newest there will ever be: it is worked on however late
        if t["status"] == "sent":
            assert t["start_lag_wall_ms"] < period_ms, t  # it never queues behind the wall clock
        else:  # a skip is announced once the next frame is captured (the event loop polls every 10-50 ms)
            assert t["start_lag_wall_ms"] < period_ms + 100.0, t
    by_frame = {r["frame"]: r for r in rows}
    for frame in skipped:
        if by_frame[frame]["status"] == "skipped":
            assert by_frame[frame]["rx"] == [] and by_frame[frame]["miou"] is None
            continue  # the loaded ego skipped it too
        entry = next(e for e in by_frame[frame]["rx"] if e["sender"] == sender)
        assert entry["status"] in ("missing", "late"), entry  # the ego may close before the skip is announced
        assert entry["status"] != "fused"
    ego_rows = [r for r in rows if r["status"] == "scored" and r["frame"] < 11]
    assert all(r["start_lag_wall_ms"] < period_ms for r in ego_rows)


def test_the_documented_default_runs_the_learned_encoder_and_fusion(runner):
    from vogs_cp.agents.checkpoints import shipped_checkpoint

    if shipped_checkpoint() is None:
        pytest.skip("no checkpoint shipped in this build: the default is the oracle")
    from vogs_cp.agents.checkpoints import load_checkpoint

    anchors = load_checkpoint(None)["encoder_config"]["num_gaussians"]
    result = runner.run("--frames", "3", name="default", models=())
    assert_ok(result)
    rows, summary = result.rows(), result.summary()
    assert {(r["encoder"], r["fusion"], r["vision_only"]) for r in rows} == {("learned", "learned", True)}
    assert [r["frame"] for r in rows] == [0, 1, 2]
    assert all(0 < r["n_gaussians_ego"] <= anchors and r["iou_single"] is not None for r in rows)
    assert summary["packets_by_status"]["fused"] == 3 * (len(summary["resolved"]["cavs"]) - 1)
    assert (summary["encoder"], summary["fusion"], summary["vision_only"]) == ("learned", "learned", True)
    assert summary["config"]["encoder"] == "auto" and summary["resolved"]["encoder"] == "learned"
    assert summary["miou"] >= summary["miou_single"]
    assert summary["device"] == ("cuda" if torch.cuda.is_available() else "cpu")


def test_max_gaussians_really_changes_what_the_learned_encoder_sends_and_ckpt_picks_the_models(runner, tmp_path):
    """--max-gaussians keeps the N most opaque; --ckpt runs the learned models of that file: an encoder-only
    copy of the shipped checkpoint makes `auto` fusion zero-shot, and the summary names the file."""
    from vogs_cp.agents.checkpoints import load_checkpoint, save_checkpoint, shipped_checkpoint

    if shipped_checkpoint() is None:
        pytest.skip("no checkpoint shipped in this build")
    ckpt = load_checkpoint(None)
    anchors = ckpt["encoder_config"]["num_gaussians"]
    encoder_only = tmp_path / "encoder-only.pt"
    save_checkpoint(encoder_only, {k: v for k, v in ckpt.items() if k not in ("fusion", "fusion_config")})
    result = runner.run("--frames", "1", "--max-gaussians", str(anchors // 4), "--ckpt", str(encoder_only),
                        name="quarter", models=("--encoder", "learned"))
    assert_ok(result)
    assert [(r["n_gaussians_ego"], r["encoder"], r["fusion"]) for r in result.rows()] == [
        (anchors // 4, "learned", "zero-shot")]
    assert result.summary()["resolved"]["checkpoint"] == str(encoder_only.resolve())
    refused = runner.run("--frames", "1", "--max-gaussians", str(anchors * 4), name="more",
                         models=("--encoder", "learned"))
    assert refused.returncode == 2
    assert f"the learned encoder of the shipped checkpoint makes {anchors} Gaussians per frame" in refused.log


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device (none in this build or machine)")
def test_encoder_and_fusion_run_on_cuda(runner):
    result = runner.run("--frames", "2", "--device", "cuda", name="cuda", models=())
    assert_ok(result)
    assert result.summary()["device"].startswith("cuda")


def _rejoin_run(runner, *, clock_args: tuple[str, ...], frames: int, name: str, env: dict | None = None):
    """Kill a sender a few frames in, start it again with run.json's rejoin command, let the run finish."""
    import json
    import os
    import shlex
    import signal
    import subprocess
    import sys
    import time

    proc, out = runner.start("--frames", str(frames), *clock_args, name=name, env=env)
    deadline, victim, rejoiner = time.monotonic() + 200, None, None
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            rows = (out / "frames.jsonl").read_text().splitlines() if (out / "frames.jsonl").exists() else []
            if victim is None and len(rows) >= 3:
                run = json.loads((out / "run.json").read_text())
                victim = next(iter(run["rejoin"]))
                os.kill(run["agents"][victim], signal.SIGKILL)
                killed_at = len(rows)
            elif victim is not None and rejoiner is None and len(rows) >= killed_at + 3:
                argv = shlex.split(run["rejoin"][victim])
                assert argv[:2] == ["vogs-cp", "agent"]
                with open(runner.tmp_path / f"{name}-rejoin.log", "wb") as log:
                    rejoiner = subprocess.Popen([sys.executable, "-m", "vogs_cp", *argv[1:]], stdout=log,
                                                stderr=subprocess.STDOUT, env={**os.environ, "OMP_NUM_THREADS": "1"})
            time.sleep(0.1)
        assert proc.wait(timeout=240) == 0, (runner.tmp_path / f"{name}.log").read_text()[-3000:]
        assert rejoiner is not None and rejoiner.wait(timeout=60) == 0, \
            (runner.tmp_path / f"{name}-rejoin.log").read_text()[-3000:]
    finally:
        if rejoiner is not None and rejoiner.poll() is None:
            rejoiner.kill()
            rejoiner.wait()
    rows = [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines()]
    return victim, [next((e["status"], e.get("reason")) for e in r["rx"] if e["sender"] == victim) for r in rows]


def test_a_killed_sender_rejoins_under_the_virtual_clock(runner, tmp_path):
    # every agent of the run encodes 0.7 s a frame, so the run outlasts the restarted sender's start-up
    env = {**slow_encoder_hook(tmp_path, delay_s=0.7), SLOW_CAV_ENV: "agent"}
    victim, statuses = _rejoin_run(runner, clock_args=(), frames=20, name="rejoin-virtual", env=env)
    away = [i for i, s in enumerate(statuses) if s == ("missing", "departed")]
    assert statuses[0] == ("fused", None) and away, statuses
    back = [i for i, s in enumerate(statuses) if s[0] == "fused" and i > away[-1]]
    assert back and all(s[0] == "fused" for s in statuses[back[0]:]), statuses  # it stays back to the end


def test_a_killed_sender_rejoins_under_the_realtime_clock(runner):
    victim, statuses = _rejoin_run(runner, clock_args=("--clock", "realtime", "--speed", "0.1"), frames=20,
                                   name="rejoin-realtime")
    away = [i for i, s in enumerate(statuses) if s[0] == "missing"]
    assert away and any(s[0] in ("fused", "late") for s in statuses[away[-1] + 1:]), statuses
