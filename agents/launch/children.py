"""Child processes of a run or a sweep: start one `python -m vogs_cp ...` with its log, read the log's
tail, and stop a set of them (a signal, a grace period, then SIGKILL)."""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

from vogs_cp.lifeline import PARENT_ENV

log = logging.getLogger(__name__)

LOG_TAIL_LINES = 20


def child_env(base: Mapping[str, str] | None = None) -> dict[str, str]:
    """A child's environment: unbuffered output, one math thread per process unless the caller set one
    (several processes share the cores; OMP_NUM_THREADS=2 for every agent made a run 4x slower)."""
    env = dict(os.environ if base is None else base)
    env.setdefault("OMP_NUM_THREADS", "1")
    env["PYTHONUNBUFFERED"] = "1"
    return env


def spawn(argv: Sequence[str], *, log_path: Path, env: Mapping[str, str] | None = None,
          pass_fds: Sequence[int] = (), prefix: Sequence[str] = ()) -> subprocess.Popen:
    """Start ``python -m vogs_cp ARGV`` in its own session (a terminal's Ctrl-C reaches only its parent,
    which stops its children in order), stdout and stderr to ``log_path``. ``pass_fds``: descriptors the
    child inherits (its credentials). ``prefix``: a command to run it through (``ip netns exec NS``, ``ssh
    HOST``); without one the child dies with this process (``vogs_cp.lifeline``)."""
    env = child_env(env)
    if not prefix or list(prefix[:3]) == ["ip", "netns", "exec"]:  # these exec: the child stays ours
        env[PARENT_ENV] = str(os.getpid())
    with open(log_path, "wb") as handle:
        return subprocess.Popen([*prefix, sys.executable, "-m", "vogs_cp", *argv], stdout=handle,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                                start_new_session=True, pass_fds=tuple(pass_fds))


def log_tail(path: Path, lines: int = LOG_TAIL_LINES) -> str:
    try:
        return "\n".join(Path(path).read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return "(no log)"


def _signal(proc: subprocess.Popen, sig: int, *, group: bool) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        if group:
            os.killpg(proc.pid, sig)
        else:
            proc.send_signal(sig)


def stop_processes(procs: Sequence[tuple[str, subprocess.Popen]], *, sig: int = signal.SIGTERM, timeout_s: float,
                   group: bool = True) -> list[str]:
    """Send ``sig`` to every process still running (its whole process group with ``group``), in order;
    wait ``timeout_s`` for all of them together, then SIGKILL the rest. -> the names that were killed."""
    running = [(name, p) for name, p in procs if p.poll() is None]
    for _, proc in running:
        _signal(proc, sig, group=group)
    deadline = time.monotonic() + timeout_s
    killed = []
    for name, proc in running:
        try:
            proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop on %s; killing it", name, signal.Signals(sig).name)
            _signal(proc, signal.SIGKILL, group=group)
            proc.wait()
            killed.append(name)
    return killed
