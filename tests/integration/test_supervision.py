"""Supervision by reason: an agent stopped by a signal before its last frame is a departure (a sender) or a
failure (an ego), never a normal end, and the summary says so."""

from __future__ import annotations

import json
import os
import signal
import textwrap
import time

import pytest

pytestmark = pytest.mark.integration


def _wait_rows(out, n: int, proc, timeout_s: float = 120.0) -> dict:
    """run.json once the run has written ``n`` rows (the run still going)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        rows = out / "frames.jsonl"
        if rows.exists() and len(rows.read_text().splitlines()) >= n:
            return json.loads((out / "run.json").read_text())
        assert proc.poll() is None, "the run ended before the test could stop an agent"
        time.sleep(0.05)
    raise AssertionError(f"no {n} rows within {timeout_s:.0f} s")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_a_sender_stopped_by_a_signal_departs_and_the_run_goes_on(runner, sig):
    proc, out = runner.start("--frames", "20", name=f"sender-{sig.name}", quiet=False)
    run = _wait_rows(out, 3, proc)
    sender = next(c for c in run["agents"] if c not in run["egos"])
    os.kill(run["agents"][sender], sig)
    assert proc.wait(timeout=180) == 0, (out.parent / f"sender-{sig.name}.log").read_text()[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is True and summary["departed_agents"] == [sender]
    rows = [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines()]
    assert any(e["sender"] == sender and e["status"] == "missing" for r in rows[-3:] for e in r["rx"])


def test_an_ego_stopped_by_sigterm_fails_the_run_naming_it(runner):
    proc, out = runner.start("--frames", "20", name="ego-term", quiet=False)
    run = _wait_rows(out, 3, proc)
    ego = run["egos"][0]
    os.kill(run["agents"][ego], signal.SIGTERM)
    assert proc.wait(timeout=120) != 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is False and f"agent {ego} was killed by SIGTERM" in summary["reason"]


EXIT_CAV_ENV = "VOGS_CP_TEST_EXIT0_CAV"


def exit_zero_hook(folder, *, after_frame: int, role: str):
    """A sitecustomize.py that makes one agent (VOGS_CP_TEST_EXIT0_CAV) end with exit code 0 right after its
    ``role`` Stats of ``after_frame``, long before the run's last frame (as a bug or a stray sys.exit would)."""
    (folder / "sitecustomize.py").write_text(textwrap.dedent(f"""
        import os, sys, time
        if "agent" in sys.argv and os.environ.get("{EXIT_CAV_ENV}") in sys.argv:
            from vogs_cp.agents.runtime import agent
            put = agent.VehicleAgent._put_stats
            def put_then_exit(self, frame, role, counters):
                put(self, frame, role, counters)
                if role == "{role}" and frame == {after_frame}:
                    time.sleep(0.5)
                    os._exit(0)
            agent.VehicleAgent._put_stats = put_then_exit
    """))
    return {"PYTHONPATH": str(folder)}


def test_a_sender_that_exits_0_early_is_a_departure(runner, tmp_path, cache_home):
    """Exit code 0 is a normal end only after an agent's last frame: a sender that ends with 0 after frame 2
    of 8 left the run, and the summary says so (before, `departed_agents: []` though rows showed it gone)."""
    from vogs_cp.scenarios import default_scenario, open_dataset

    scenario = open_dataset(default_scenario(cache_dir=cache_home / "vogs-cp")).scenarios[0]
    sender = next(c for c in scenario.cav_ids if c != scenario.ego_id)
    env = {**exit_zero_hook(tmp_path, after_frame=2, role="sender"), EXIT_CAV_ENV: sender}
    result = runner.run("--frames", "8", name="exit0-sender", env=env, quiet=False)
    assert result.returncode == 0, result.report()
    summary = result.summary()
    assert summary["complete"] is True and summary["departed_agents"] == [sender]
    assert f"agent {sender} exited with code 0 after frame" in result.log
    last = result.rows()[-1]
    assert next(e for e in last["rx"] if e["sender"] == sender)["status"] == "missing"


def test_an_ego_that_exits_0_early_fails_the_run_naming_it(runner, tmp_path, cache_home):
    from vogs_cp.scenarios import default_scenario, open_dataset

    ego = open_dataset(default_scenario(cache_dir=cache_home / "vogs-cp")).scenarios[0].ego_id
    env = {**exit_zero_hook(tmp_path, after_frame=2, role="ego"), EXIT_CAV_ENV: ego}
    result = runner.run("--frames", "8", name="exit0-ego", env=env, quiet=False)
    assert result.returncode != 0, result.report()
    summary = result.summary()
    assert summary["complete"] is False
    assert f"agent {ego} exited with code 0 before its last frame" in summary["reason"], summary["reason"]


def test_a_paused_sender_is_named_while_it_is_paused(runner):
    """SIGSTOP for 3 s (within Zenoh's lease): the launcher says which process is paused and when it goes on;
    the run completes with every frame."""
    proc, out = runner.start("--frames", "20", name="paused", quiet=False)
    run = _wait_rows(out, 3, proc)
    sender = next(c for c in run["agents"] if c not in run["egos"])
    os.kill(run["agents"][sender], signal.SIGSTOP)
    time.sleep(3.0)
    os.kill(run["agents"][sender], signal.SIGCONT)
    assert proc.wait(timeout=180) == 0, (out.parent / "paused.log").read_text()[-3000:]
    log = (out.parent / "paused.log").read_text()
    assert f"agent {sender} is paused (stopped by a signal)" in log
    assert f"agent {sender} goes on after" in log
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is True and summary["rows"] == 20


LEASE_S = 3  # Zenoh's lease of the run below (10 s by default): a pause past it ends a session


def test_a_sender_paused_past_zenohs_lease_ends_with_one_line_and_its_own_code(runner, tmp_path):
    """SIGSTOP for 5 s against a 3 s lease (set for this run by its --zenoh-config file): the router counts the
    sender gone, and on SIGCONT its session has lost the router. The sender ends with one line that says so and
    names its pause (no Zenoh error, no traceback) and exit code 3 (SESSION_LOST_EXIT); the run's reason is the
    launcher's, naming the pause."""
    from vogs_cp.agents.runtime.session import SESSION_LOST_EXIT

    lease = tmp_path / "lease.json5"
    lease.write_text(f"{{transport: {{link: {{tx: {{lease: {LEASE_S * 1000}}}}}}}}}\n")
    proc, out = runner.start("--frames", "20", "--zenoh-config", str(lease), name="paused-long", quiet=False)
    run = _wait_rows(out, 3, proc)
    sender = next(c for c in run["agents"] if c not in run["egos"])
    os.kill(run["agents"][sender], signal.SIGSTOP)
    time.sleep(LEASE_S + 2.0)
    os.kill(run["agents"][sender], signal.SIGCONT)
    assert proc.wait(timeout=120) != 0, (out.parent / "paused-long.log").read_text()[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is False
    assert summary["reason"].startswith(f"agent {sender} lost its session to the Zenoh router and stopped (exit code "
                                        f"{SESSION_LOST_EXIT})"), summary["reason"]
    assert f"; paused: agent {sender} for " in summary["reason"], summary["reason"]
    text = (out / "logs" / f"{sender}.log").read_text()
    last = text.strip().splitlines()[-1]
    assert f"agent {sender}: its session to the Zenoh router was lost, probably because this agent was paused for " \
           in last and f"longer than Zenoh's lease ({LEASE_S} s)" in last and f"(exit code {SESSION_LOST_EXIT})" in last, text[-3000:]
    paused_s = float(last.split("paused for ")[1].split(" s")[0])
    assert LEASE_S < paused_s < LEASE_S + 4, last
    assert "ZError" not in text and "Traceback" not in text, text[-3000:]
