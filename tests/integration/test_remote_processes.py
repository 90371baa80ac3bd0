"""Processes started through `--host-prefix` never outlive their run (issue 33): the launcher's stop by pid reaches
only the prefix's own process (an ssh client), so the broker and the agents watch the launcher on Zenoh and stop
when it ends the run or its liveliness token goes.

"ssh host-b" whose hang-up never reaches the remote command is modelled by a wrapper that starts the command in a
session of its own (`setsid`: no signal to the wrapper's process group reaches it, no PDEATHSIG either) and waits
for it; the command's pid goes to a file, as nothing of the run knows it.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import time
from pathlib import Path

import pytest
from proc_helpers import pid_alive

pytestmark = pytest.mark.integration

GONE_WITHIN_S = 5.0

DETACH = """#!/bin/sh
# like "ssh host CMD" whose hang-up never reaches CMD: CMD in a session of its own, its pid in $1
pidfile=$1; shift
setsid "$@" &
echo $! > "$pidfile"
wait $!
"""


class Detached:
    """``--host-prefix`` flags that start processes through the wrapper, and their pids (killed at teardown)."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.script = folder / "detach.sh"
        self.script.write_text(DETACH)
        self.names: list[str] = []

    def flags(self, *names: str) -> list[str]:
        self.names += names
        return [f"--host-prefix={name}=sh {self.script} {self.folder / f'{name}.pid'}" for name in names]

    def pid(self, name: str, timeout_s: float = 60.0) -> int:
        path = self.folder / f"{name}.pid"
        deadline = time.monotonic() + timeout_s
        while not (path.exists() and path.read_text().strip()):
            assert time.monotonic() < deadline, f"no pid of {name} in {timeout_s:.0f} s"
            time.sleep(0.05)
        return int(path.read_text())

    def pids(self) -> dict[str, int]:
        return {n: self.pid(n) for n in self.names if (self.folder / f"{n}.pid").exists()}

    def gone_after(self, t0: float, timeout_s: float = 15.0) -> dict[str, float | None]:
        """name -> seconds from ``t0`` (monotonic) until its process was gone (None: still there after timeout_s)."""
        pids, gone = self.pids(), {}
        while time.monotonic() - t0 < timeout_s and len(gone) < len(pids):
            for name, pid in pids.items():
                if name not in gone and not pid_alive(pid):
                    gone[name] = round(time.monotonic() - t0, 2)
            time.sleep(0.01)
        return {name: gone.get(name) for name in pids}

    def kill_leftovers(self) -> list[str]:
        left = []
        for name, pid in self.pids().items():
            if pid_alive(pid):
                left.append(name)
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
        return left


@pytest.fixture
def detached(tmp_path):
    folder = tmp_path / "detached"
    folder.mkdir()
    helper = Detached(folder)
    yield helper
    assert not helper.kill_leftovers(), "processes started through the prefix outlived the test"


def _scenario(cache_home):
    from vogs_cp.scenarios import default_scenario, open_dataset

    return open_dataset(default_scenario(cache_dir=cache_home / "vogs-cp")).scenarios[0]


def test_a_detached_broker_and_sender_stop_at_the_runs_end(runner, detached, cache_home):
    """A clean run whose broker and one sender start through a prefix that forwards no signal: the broker stops on
    the launcher's end of the run (before, it kept listening), before the summary is written, which has its
    totals and counts."""
    scenario = _scenario(cache_home)
    sender = next(c for c in scenario.cav_ids if c != scenario.ego_id)
    result = runner.run("--frames", "6", *detached.flags("broker", sender), name="detached-end")
    t_end = time.monotonic()
    assert result.returncode == 0, result.report()
    gone = detached.gone_after(t_end)
    assert all(s is not None and s < GONE_WITHIN_S for s in gone.values()), gone
    summary = result.summary()
    assert summary["complete"] is True and summary["rows"] == 6 and summary["departed_agents"] == []
    broker_log = (result.out / "logs" / "broker.log").read_text()
    assert "broker: the launcher ended the run: shutting down" in broker_log, broker_log[-2000:]
    counts = result.out / "logs" / "broker.counts.json"  # written as the broker closes: before the summary
    assert counts.exists() and counts.stat().st_mtime <= (result.out / "summary.json").stat().st_mtime
    assert any(r["kind"] == "total" for r in result.links())


def test_a_detached_broker_and_sender_stop_when_the_launcher_is_killed(runner, detached, cache_home):
    """SIGKILL of the launcher mid-run: nothing tells the run's end, its token goes; the broker and the sender on
    the "other host" stop within seconds, the sender naming the launcher's departure."""
    scenario = _scenario(cache_home)
    sender = next(c for c in scenario.cav_ids if c != scenario.ego_id)
    proc, out = runner.start("--frames", "20", *detached.flags("broker", sender), name="detached-kill")
    deadline = time.monotonic() + 120
    while not ((out / "frames.jsonl").exists() and len((out / "frames.jsonl").read_text().splitlines()) >= 3):
        assert proc.poll() is None and time.monotonic() < deadline, (out.parent / "detached-kill.log").read_text()
        time.sleep(0.05)
    pids = detached.pids()
    assert set(pids) == {"broker", sender} and all(pid_alive(p) for p in pids.values())
    proc.kill()
    proc.wait()
    gone = detached.gone_after(time.monotonic())
    assert all(s is not None and s < GONE_WITHIN_S for s in gone.values()), gone
    broker_log = (out / "logs" / "broker.log").read_text()
    assert "broker: the launcher left the run (its liveliness token went" in broker_log, broker_log[-2000:]
    sender_log = (out / "logs" / f"{sender}.log").read_text()
    assert f"agent {sender}: the launcher left the run" in sender_log, sender_log[-2000:]
    assert json.loads((out / "run.json").read_text())["broker_pid"] != pids["broker"]  # the wrapper's, not its
