"""The vehicle runtime as users run it: the documented default (learned encoder and fusion), the real-time
clock dropping stale work at its stage instead of drifting, fusing in most frames and waiting for every agent
(and for the broker's subscriptions) before frame 0, and the device flag."""

from __future__ import annotations

import textwrap

import pytest
import torch

pytestmark = pytest.mark.integration

SLOW_CAV_ENV = "VOGS_CP_TEST_SLOW_CAV"  # read by this test's sitecustomize only, never by the product


def assert_ok(result):
    assert result.returncode == 0, result.report()


def slow_encoder_hook(folder, *, delay_s: float, until=None):
    """A sitecustomize.py that makes one agent's encoder sleep (while the file ``until`` does not exist, if
    given): Python imports it at start-up in every child process whose PYTHONPATH holds ``folder``; it acts only
    in the agent named by VOGS_CP_TEST_SLOW_CAV."""
    until = None if until is None else str(until)
    (folder / "sitecustomize.py").write_text(textwrap.dedent(f"""
        import os, sys, time
        if "agent" in sys.argv and os.environ.get("{SLOW_CAV_ENV}") in sys.argv:
            from vogs_cp.agents.runtime import models
            fast = models.OracleEncoder.encode
            def slow(self, frame):
                if {until!r} is None or not os.path.exists({until!r}):
                    time.sleep({delay_s})
                return fast(self, frame)
            models.OracleEncoder.encode = slow
    """))
    return {"PYTHONPATH": str(folder)}


def test_realtime_clock_drops_stale_work_at_its_stage_instead_of_drifting(runner, tmp_path, cache_home):
    """One sender encodes 2.5 frame periods per frame: the frames its encoder never got to are dropped at
    ``encode``, the ones it finished after their deadline at ``package``; it never queues behind the wall
    clock, and the ego still scores every frame (counts and statuses only, no wall times)."""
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
    assert sorted(t["frame"] for t in mine) == list(range(12)), "one tx line per frame: sent or skipped"
    stages = [t["reason"].split(":")[0] for t in mine if t["status"] == "skipped"]
    assert stages.count("encode") >= 4, stages  # at most one frame in 2.5 is encoded at all
    assert set(stages) <= {"encode", "package"}, stages
    assert summary["skipped_frames"][sender] == len(stages)
    by_frame = {r["frame"]: r for r in rows}
    for t in mine:
        if t["status"] == "skipped" and by_frame[t["frame"]]["status"] == "scored":
            entry = next(e for e in by_frame[t["frame"]]["rx"] if e["sender"] == sender)
            assert entry["status"] in ("missing", "late"), entry  # the ego may close before the skip is heard
    scored = [r for r in rows if r["status"] == "scored"]
    assert len(scored) >= 9, [r.get("reason") for r in rows]  # the other sender and the ego keep up
    assert all(r["reason"].startswith("close:") for r in rows if r["status"] == "skipped")


def test_realtime_clock_fuses_packets_in_most_frames(runner):
    """The default models under the real-time clock at a speed a loaded machine holds: packets are fused in
    most frames, every frame has a row, and every skip names its stage (counts and statuses only)."""
    result = runner.run("--frames", "8", "--clock", "realtime", "--speed", "0.25", name="live", models=())
    assert_ok(result)
    rows, summary = result.rows(), result.summary()
    assert [r["frame"] for r in rows] == list(range(8))
    with_packets = [r for r in rows if r["status"] == "scored" and any(e["status"] == "fused" for e in r["rx"])]
    assert len(with_packets) > len(rows) / 2, [(r["status"], [e["status"] for e in r["rx"]]) for r in rows]
    assert summary["packets_by_status"]["fused"] > summary["packets_by_status"]["late"]
    for t in result.tx():
        if t["status"] == "skipped":
            assert t["reason"].split(":")[0] in ("encode", "package"), t
    for r in rows:
        if r["status"] == "skipped":
            assert r["reason"].startswith("close:"), r
    # a clean run's own messages are never dropped (an ego that announced a frame at capture once sent its
    # sender Stats of it twice: the broker, the ego and the launcher counted the second a replay)
    assert summary["dropped_by_reason"] == {}, summary["dropped_by_process"]


def test_an_agent_that_falls_behind_encodes_with_the_fallback_and_its_rows_say_so(runner):
    """The default models at three times real time (a 30 Hz clock that two cores do not carry): the ego's own
    Gaussians are done after their deadline, so it steps to the fallback (`fast`, --fallback auto); each row
    made with it says so and holds the fallback's 2,400 Gaussians, the others the default's 4,800, and the
    summary counts the frames (counts and statuses only)."""
    result = runner.run("--frames", "20", "--clock", "realtime", "--speed", "3", name="fallback", models=())
    assert_ok(result)
    rows, summary = result.rows(), result.summary()
    ego = summary["resolved"]["egos"][0]
    assert summary["resolved"]["fallback"].endswith("vogs_cp_fast.pt")
    scored = [r for r in rows if r["status"] == "scored"]
    on = [r for r in scored if r.get("fallback")]
    assert on, [(r["status"], r.get("reason")) for r in rows]
    assert {r["n_gaussians_ego"] for r in on} == {2400}
    assert {r["n_gaussians_ego"] for r in scored if not r.get("fallback")} <= {4800}
    sent: dict[str, set[int]] = {}
    for t in result.tx():
        if t.get("fallback"):
            assert t["status"] == "sent", t
            sent.setdefault(t["sender"], set()).add(t["frame"])
    assert summary["fallback_frames"] == {**{s: len(f) for s, f in sent.items()}, ego: len(on)}


def late_start_hook(folder, *, delay_s: float = 0.0, until=None):
    """A sitecustomize.py that holds one agent (VOGS_CP_TEST_SLOW_CAV) back before it warms up: ``delay_s``, then
    until the file ``until`` exists, if given."""
    until = None if until is None else str(until)
    (folder / "sitecustomize.py").write_text(textwrap.dedent(f"""
        import os, sys, time
        if "agent" in sys.argv and os.environ.get("{SLOW_CAV_ENV}") in sys.argv:
            from vogs_cp.agents.runtime import agent
            start = agent.VehicleAgent.start
            def late(self):
                time.sleep({delay_s})
                while {until!r} is not None and not os.path.exists({until!r}):
                    time.sleep(0.05)
                return start(self)
            agent.VehicleAgent.start = late
    """))
    return {"PYTHONPATH": str(folder)}


def test_realtime_frame_zero_waits_for_an_agent_that_is_ready_late(runner, tmp_path, cache_home):
    """A sender ready several seconds after the others: frame 0 is captured only once it is ready, so no
    frame is skipped for it before then and the ego never lists it missing for want of its beacon."""
    from vogs_cp.scenarios import default_scenario, open_dataset

    scenario = open_dataset(default_scenario(cache_dir=cache_home / "vogs-cp")).scenarios[0]
    late = next(c for c in scenario.cav_ids if c != scenario.ego_id)
    env = late_start_hook(tmp_path, delay_s=4.0)  # longer than the frames (6 x 400 ms) and the grace (1 s)
    result = runner.run("--frames", "6", "--clock", "realtime", "--speed", "0.25", name="late",
                        env={**env, SLOW_CAV_ENV: late})
    assert_ok(result)
    rows, tx = result.rows(), result.tx()
    assert [r["frame"] for r in rows] == list(range(6))
    mine = [t for t in tx if t["sender"] == late]
    assert sorted(t["frame"] for t in mine) == list(range(6))
    assert [t for t in mine if t["status"] == "skipped"] == []
    for r in rows:
        entry = next((e for e in r["rx"] if e["sender"] == late), None)
        assert entry is None or entry.get("reason") not in ("no_beacon", "departed", "skipped"), (r["frame"], entry)
    assert "step: ready" in (result.out / "logs" / f"{late}.log").read_text()


def test_the_clock_waits_for_a_broker_that_listens_before_it_has_subscribed(runner, tmp_path):
    """The broker's router listens from zenoh.open on and its subscribers come after: with them 3 s apart, a
    lone ego ready at once (oracle encoder) had its frame-0 beacon routed to nobody, the broker flushed the frame
    to no receiver and the ego waited 120 s for that flush (seen once in CI, on a loaded machine)."""
    (tmp_path / "sitecustomize.py").write_text(textwrap.dedent("""
        import sys, time
        if "broker" in sys.argv:
            import zenoh
            opened = zenoh.open
            def slow(config):
                session = opened(config)
                time.sleep(3.0)
                return session
            zenoh.open = slow
    """))
    result = runner.run("--frames", "3", "--cavs", "1", name="slow-broker", env={"PYTHONPATH": str(tmp_path)})
    assert_ok(result)
    assert [r["frame"] for r in result.rows()] == [0, 1, 2] and result.summary()["complete"] is True
    assert "still waiting" not in result.log


def test_the_documented_default_runs_the_learned_encoder_and_fusion(runner, shipped_checkpoint_path):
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
    import hashlib

    shipped = shipped_checkpoint_path
    assert summary["resolved"]["checkpoint"] == str(shipped)
    assert summary["resolved"]["checkpoint_sha256"] == hashlib.sha256(shipped.read_bytes()).hexdigest()


def test_max_gaussians_really_changes_what_the_learned_encoder_sends_and_ckpt_picks_the_models(runner, tmp_path,
                                                                                              shipped_checkpoint_path):
    """--max-gaussians keeps the N most opaque; --ckpt runs the learned models of that file: an encoder-only
    copy of the shipped checkpoint makes `auto` fusion zero-shot, and the summary names the file."""
    from vogs_cp.agents.checkpoints import load_checkpoint, save_checkpoint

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


def test_ckpt_fast_runs_the_shipped_half_size_models_by_name(runner):
    """`--ckpt fast` resolves to the checkpoint shipped beside the default: its 2,400 Gaussians per frame
    go through the learned fusion, and the summary names the file."""
    from vogs_cp.agents.checkpoints import shipped_names

    result = runner.run("--frames", "1", "--ckpt", "fast", name="fast", models=())
    assert_ok(result)
    rows = result.rows()
    assert [(r["n_gaussians_ego"], r["encoder"], r["fusion"]) for r in rows] == [(2400, "learned", "learned")]
    assert any(e["status"] == "fused" for r in rows for e in r["rx"])
    assert result.summary()["resolved"]["checkpoint"] == str(shipped_names()["fast"])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device (none in this build or machine)")
def test_encoder_and_fusion_run_on_cuda(runner):
    result = runner.run("--frames", "2", "--device", "cuda", name="cuda", models=())
    assert_ok(result)
    assert result.summary()["device"].startswith("cuda")


def _rejoin_run(runner, *, clock_args: tuple[str, ...], frames: int, name: str, env: dict | None = None,
                gate=None):
    """Kill a sender a few frames in, start it again with run.json's rejoin command, let the run finish.
    ``gate``: a file made once the restarted sender says it is ready."""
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
            elif victim is not None and rejoiner is None and len(rows) >= killed_at + 1:
                argv = shlex.split(run["rejoin"][victim])
                assert argv[:2] == ["vogs-cp", "agent"]
                with open(runner.tmp_path / f"{name}-rejoin.log", "wb") as log:
                    rejoiner = subprocess.Popen([sys.executable, "-m", "vogs_cp", *argv[1:]], stdout=log,
                                                stderr=subprocess.STDOUT, env={**os.environ, "OMP_NUM_THREADS": "1"})
            elif gate is not None and rejoiner is not None and not gate.exists() \
                    and "step: ready" in (runner.tmp_path / f"{name}-rejoin.log").read_text(errors="replace"):
                gate.touch()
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
    # every agent of the run encodes 0.7 s a frame until the restarted sender is ready, so the run outlasts its
    # start-up however long it takes
    gate = tmp_path / "rejoined"
    env = {**slow_encoder_hook(tmp_path, delay_s=0.7, until=gate), SLOW_CAV_ENV: "agent"}
    victim, statuses = _rejoin_run(runner, clock_args=(), frames=20, name="rejoin-virtual", env=env, gate=gate)
    away = [i for i, s in enumerate(statuses) if s == ("missing", "departed")]
    assert statuses[0] == ("fused", None) and away, statuses
    back = [i for i, s in enumerate(statuses) if s[0] == "fused" and i > away[-1]]
    assert back and all(s[0] == "fused" for s in statuses[back[0]:]), statuses  # it stays back to the end


def test_a_killed_sender_rejoins_under_the_realtime_clock(runner):
    victim, statuses = _rejoin_run(runner, clock_args=("--clock", "realtime", "--speed", "0.1"), frames=14,
                                   name="rejoin-realtime")
    away = [i for i, s in enumerate(statuses) if s[0] == "missing"]
    assert away and any(s[0] in ("fused", "late") for s in statuses[away[-1] + 1:]), statuses
