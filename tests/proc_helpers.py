"""Process and shared-memory helpers for tests that start processes or open Zenoh sessions.

Import them as ``from proc_helpers import ...`` (a unique module name: tests/integration has a
conftest.py of its own, so ``from conftest import`` would depend on the order of collection).
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import pytest

log = logging.getLogger("tests")

SHM_DIR = Path("/dev/shm")
DEFAULT_STOP_TIMEOUT_S = 10.0


def vogs_cp_argv(*args: str) -> list[str]:
    """The argv that runs ``vogs-cp ARGS...`` with this interpreter (no PATH lookup)."""
    return [sys.executable, "-m", "vogs_cp", *map(str, args)]


def child_env(extra: dict[str, str] | None = None) -> dict[str, str]:
    """The environment for a test subprocess: one thread per math library, unbuffered output."""
    env = dict(os.environ)
    env.update({"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"})
    env.update(extra or {})
    return env


def stop_process(proc: subprocess.Popen, *, timeout_s: float = DEFAULT_STOP_TIMEOUT_S) -> int:
    """Stop ``proc`` by its PID: SIGTERM, then SIGKILL if it has not exited after ``timeout_s``.

    Returns its exit code (negative: the signal that ended it).
    """
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.kill(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            log.warning("pid %d ignored SIGTERM for %.1f s: SIGKILL", proc.pid, timeout_s)
            with contextlib.suppress(ProcessLookupError):
                os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=timeout_s)
    return int(proc.returncode)


@contextlib.contextmanager
def managed_process(
    argv: Sequence[str],
    *,
    log_path: Path | None = None,
    env: dict[str, str] | None = None,
    cwd: Path | None = None,
    stop_timeout_s: float = DEFAULT_STOP_TIMEOUT_S,
) -> Iterator[subprocess.Popen]:
    """Start ``argv`` and always stop it by PID on exit of the block, however the block ends."""
    out = open(log_path, "wb") if log_path is not None else subprocess.DEVNULL
    try:
        proc = subprocess.Popen(
            list(argv), stdout=out, stderr=subprocess.STDOUT, env=env or child_env(), cwd=cwd
        )
        try:
            yield proc
        finally:
            stop_process(proc, timeout_s=stop_timeout_s)
    finally:
        if log_path is not None:
            out.close()


def wait_until(
    predicate: Callable[[], object], *, timeout_s: float, what: str, interval_s: float = 0.01
) -> object:
    """Poll ``predicate`` until it returns something truthy; fail the test after ``timeout_s``.

    For state outside the test process (files, other processes); inside it, wait on an Event.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s:.1f} s waiting for {what}")
        time.sleep(interval_s)


class ProcessGroup:
    """Processes started by one test, stopped in reverse order at teardown."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self._stack = contextlib.ExitStack()
        self._logs: dict[int, Path] = {}

    def start(
        self,
        argv: Sequence[str],
        *,
        name: str,
        env: dict[str, str] | None = None,
        cwd: Path | None = None,
        stop_timeout_s: float = DEFAULT_STOP_TIMEOUT_S,
    ) -> subprocess.Popen:
        log_path = self.log_dir / f"{name}.log"
        proc = self._stack.enter_context(
            managed_process(argv, log_path=log_path, env=env, cwd=cwd, stop_timeout_s=stop_timeout_s)
        )
        self._logs[proc.pid] = log_path
        return proc

    def output(self, proc: subprocess.Popen) -> str:
        """What ``proc`` wrote to stdout and stderr so far."""
        return self._logs[proc.pid].read_text(errors="replace")

    def close(self) -> None:
        self._stack.close()


def _zenoh_shm_files() -> set[Path]:
    return set(SHM_DIR.glob("*.zenoh")) if SHM_DIR.is_dir() else set()


class ShmGuard:
    def __init__(self) -> None:
        self.before = _zenoh_shm_files()

    def new_files(self) -> list[Path]:
        return sorted(_zenoh_shm_files() - self.before)

    def remove_new_files(self) -> list[Path]:
        removed = self.new_files()
        for path in removed:
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
        return removed


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie child of ours has exited; only a process still running counts.
    with contextlib.suppress(OSError):
        state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
        return state != "Z"
    return False
