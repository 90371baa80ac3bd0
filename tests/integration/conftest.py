"""Real multi-process runs: `vogs-cp run` as a subprocess over Zenoh on 127.0.0.1.

Every test checks afterwards that the launcher, the broker and every agent it started are gone
(their PIDs come from `<out>/run.json`) and kills any that are not.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from proc_helpers import pid_alive

RUN_TIMEOUT_S = 240.0
HERE = Path(__file__).resolve().parent


@pytest.hookimpl(tryfirst=True)  # before `-m` deselects by marker
def pytest_collection_modifyitems(config, items):
    """Every test of this folder is marked integration, whether or not its module says so: the fast tier,
    `pytest -m "not integration"`, never starts a run."""
    for item in items:
        if HERE in item.path.resolve().parents:
            item.add_marker(pytest.mark.integration)
ORACLE = ("--encoder", "oracle", "--fusion", "zero-shot")


def run_argv(*args: str) -> list[str]:
    return [sys.executable, "-m", "vogs_cp", "run", *args]


def run_env(cache_home: Path) -> dict[str, str]:
    return dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1", XDG_CACHE_HOME=str(cache_home))


def dump_stacks(pids: list[int]) -> None:
    """SIGUSR1: each vogs-cp process prints its threads' stacks into its log (how a hang says where it is)."""
    for pid in pids:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGUSR1)
    time.sleep(1.0)


def process_logs(out: Path, tail_chars: int = 2500) -> str:
    """The end of each process's log of a run (broker and agents), for the message of a failed test."""
    parts = []
    for path in sorted((out / "logs").glob("*.log")):
        text = path.read_text(errors="replace")
        parts.append(f"\n--- {path.name} (last {min(len(text), tail_chars)} of {len(text)} characters) ---\n"
                     f"{text[-tail_chars:]}")
    return "".join(parts)


@pytest.fixture(scope="session")
def cache_home() -> Path:
    """The XDG cache of this test session (tests/conftest.py), holding the embedded default scenario
    (generated once)."""
    from vogs_cp.scenarios import default_scenario

    default_scenario()
    return Path(os.environ["XDG_CACHE_HOME"])


@dataclass
class RunResult:
    returncode: int
    out: Path
    log: str  # the launcher's stdout and stderr
    processes: str = ""  # for a failed run: the end of each process's log, and why the runner stopped it

    def report(self, chars: int = 12000) -> str:
        """What a failed test shows: the end of the launcher's output, then the processes' logs."""
        return self.log[-chars // 2:] + self.processes[-chars // 2:]

    def rows(self) -> list[dict]:
        return [json.loads(line) for line in (self.out / "frames.jsonl").read_text().splitlines() if line]

    def summary(self) -> dict:
        return json.loads((self.out / "summary.json").read_text())

    def tx(self) -> list[dict]:
        path = self.out / "tx.jsonl"
        return [json.loads(line) for line in path.read_text().splitlines() if line] if path.exists() else []

    def links(self) -> list[dict]:
        path = self.out / "links.jsonl"
        return [json.loads(line) for line in path.read_text().splitlines() if line] if path.exists() else []


class Runner:
    def __init__(self, tmp_path: Path, cache_home: Path, shm_guard) -> None:
        self.tmp_path, self.cache_home, self.shm_guard = tmp_path, cache_home, shm_guard
        self.started: list[tuple[subprocess.Popen, Path]] = []

    def start(self, *args: str, name: str = "run", models: tuple[str, ...] = ORACLE,
              env: dict[str, str] | None = None, quiet: bool = True) -> tuple[subprocess.Popen, Path]:
        """``models``: the encoder and fusion flags (the fast LiDAR oracle unless a test asks otherwise)."""
        out = self.tmp_path / name
        log_path = self.tmp_path / f"{name}.log"
        with open(log_path, "wb") as handle:
            proc = subprocess.Popen(
                run_argv("--out", str(out), *(("--quiet",) if quiet else ()), "--rerun", "none", *models, *args),
                stdout=handle, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                env={**run_env(self.cache_home), **(env or {})},
            )
        self.started.append((proc, out))
        return proc, out

    def run(self, *args: str, name: str = "run", timeout_s: float = RUN_TIMEOUT_S, models: tuple[str, ...] = ORACLE,
            env: dict[str, str] | None = None, quiet: bool = True) -> RunResult:
        proc, out = self.start(*args, name=name, models=models, env=env, quiet=quiet)
        timed_out = False
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            timed_out = True
            dump_stacks([proc.pid, *self.run_pids(out)])
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=30)
        log = (self.tmp_path / f"{name}.log").read_text(errors="replace")
        processes = ""
        if timed_out:
            processes = f"\n[test runner] the run did not end in {timeout_s:.0f} s and got SIGINT\n"
        if proc.returncode != 0:
            processes += process_logs(out)
        return RunResult(proc.returncode, out, log, processes)

    @staticmethod
    def run_pids(out: Path) -> list[int]:
        """The broker's and the agents' PIDs (from run.json; none before the launcher wrote it)."""
        path = out / "run.json"
        if not path.exists():
            return []
        run = json.loads(path.read_text())
        return [*run["agents"].values(), run["broker_pid"]]

    def leftover_pids(self, out: Path) -> list[int]:
        pids = self.run_pids(out)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and any(pid_alive(p) for p in pids):
            time.sleep(0.1)
        return [p for p in pids if pid_alive(p)]

    def close(self) -> list[int]:
        leftovers = []
        for proc, out in self.started:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            for pid in self.leftover_pids(out):
                leftovers.append(pid)
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(pid, signal.SIGKILL)
        return leftovers


@pytest.fixture(scope="module")
def module_runner(tmp_path_factory, cache_home):
    """A runner whose runs serve every test of one module (a baseline that several tests compare with),
    checked like ``runner``'s when the module is done."""
    from proc_helpers import ShmGuard

    guard = ShmGuard()
    r = Runner(tmp_path_factory.mktemp("module-runs"), cache_home, guard)
    yield r
    leftovers = r.close()
    assert not leftovers, f"processes left running after the run: {leftovers}"
    assert not guard.remove_new_files(), "the run left /dev/shm/*.zenoh files behind"


@pytest.fixture
def runner(tmp_path, cache_home, zenoh_shm_guard):
    r = Runner(tmp_path, cache_home, zenoh_shm_guard)
    yield r
    leftovers = r.close()
    assert not leftovers, f"processes left running after the run: {leftovers}"
    assert not zenoh_shm_guard.new_files(), "the run left /dev/shm/*.zenoh files behind"
