"""A run's local agents forked from one process that has already imported them, instead of each starting
Python and importing torch, numba and the models anew (about 3 s of CPU an agent by ``python -X importtime``
on 2 cores of an AMD EPYC; bench/start.py: the default run, learned encoder and fusion, 20 frames of the default
scenario, 8.07 s forked against 11.50 s with ``VOGS_CP_FORK=0``).

The server is multiprocessing's ``forkserver``: a fresh process, started once per launcher with the
children's environment (``child_env``), that imports ``PRELOAD`` and then forks one child per request. It runs
nothing of the method before a fork (no torch op, no kernel call, no session, one thread), so each child is a
clean process with the imports done. A child is what ``children.spawn`` makes, started another way: its own
session (a terminal's Ctrl-C reaches only the launcher), stdout and stderr into its log, the environment and
descriptors it was given, ``vogs-cp agent ...`` run by ``vogs_cp.cli`` and its exit code. It dies with the
server (PDEATHSIG, ``vogs_cp.lifeline``), which ends when the launcher's end of its pipe closes, whatever
ended the launcher; a child holds no copy of that pipe.

Processes started through ``--host-prefix`` (another host), the broker (no torch) and a sweep's runs start as
before; so does an agent restarted with its ``rejoin`` command. A program that calls ``launch_run`` itself
guards its main part with ``if __name__ == "__main__"`` (multiprocessing's rule: each child imports the main
module, ``vogs-cp`` and ``python -m vogs_cp`` are guarded)."""

from __future__ import annotations

import contextlib
import ctypes
import importlib
import logging
import multiprocessing
import multiprocessing.forkserver
import multiprocessing.reduction
import os
import subprocess
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

from vogs_cp.agents.launch.children import child_env
from vogs_cp.lifeline import PARENT_ENV, die_with_parent

log = logging.getLogger(__name__)

# what an agent imports before it is ready, heaviest first (`python -X importtime`): torch with the dataset
# reader and checkpoints (resolve), the runtime, numba and the compiled kernels' modules, the file readers
PRELOAD = (
    "vogs_cp.agents.launch.resolve",
    "vogs_cp.agents.runtime.agent",
    "vogs_cp.agents.runtime.models",
    "vogs_cp.agents.cli.agent",
    "numba",
    "numba.np.linalg",
    "vogs_cp_core._encoder_numba",
    "vogs_cp_core._neighbors_numba",
    "vogs_cp_core._splat_numba",
    "vogs_cp_core._oracle_numba",
    "vogs_cp_core._metrics_numba",
    "vogs_cp.scenarios.pcd",
    "PIL.Image",
    "yaml",
)
FORK_ENV = "VOGS_CP_FORK"  # "0": every agent starts as its own `vogs-cp agent` process (bench/start.py compares)
_CONTEXT = multiprocessing.get_context("forkserver")
_PR_SET_NAME = 15


def forking() -> bool:
    """Whether local agents are forked from the fork server (unless ``VOGS_CP_FORK=0``)."""
    return os.environ.get(FORK_ENV, "1") != "0"


def start_server() -> None:
    """Start the fork server now (it imports ``PRELOAD`` while the launcher goes on), in the children's
    environment: what torch and numpy read at import (one math thread) is the server's."""
    _CONTEXT.set_forkserver_preload(list(PRELOAD))
    env = child_env()
    saved = {key: os.environ.get(key) for key in env}
    os.environ.update(env)
    try:
        multiprocessing.forkserver.ensure_running()
    except OSError as exc:  # the launcher says it per agent, when each one starts on its own instead
        log.debug("no fork server: %s", exc)
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def stop_server() -> None:
    """Stop this process's fork server, if it runs (a caller of ``launch_run`` done with its runs: a launcher
    that ends takes its server along by itself)."""
    multiprocessing.forkserver._forkserver._stop()  # private, but what CPython's own tests stop it with


class _Inherited:
    """A descriptor handed to the forked child (its number there may differ)."""

    def __init__(self, fd: int) -> None:
        self.fd = fd

    def __reduce__(self):
        return _inherited_fd, (multiprocessing.reduction.DupFd(self.fd),)


def _inherited_fd(dup) -> int:
    return dup.detach()


def _child(argv: list[str], env: dict[str, str], log_fd: int, fds: dict[int, int]) -> None:
    """The forked agent: ``spawn``'s child, from here on. ``fds``: the launcher's number of each descriptor
    passed -> its number here; a flag's value that names one (``--secrets-fd``) is changed to match."""
    os.setsid()
    os.dup2(log_fd, 1)
    os.dup2(log_fd, 2)
    os.close(log_fd)
    server = multiprocessing.forkserver._forkserver
    if getattr(server, "_forkserver_alive_fd", None) is not None:  # the server's pipe from the launcher: only
        with contextlib.suppress(OSError):  # the launcher holds its end, so the server ends with the launcher
            os.close(server._forkserver_alive_fd)
        server._forkserver_alive_fd = None
    os.environ.clear()
    os.environ.update(env)
    os.environ[PARENT_ENV] = str(os.getppid())
    die_with_parent()  # the server: from here on, before the site hooks run
    # the default start method of a process started by ``spawn`` (numba's threads take a lock of its context,
    # which the forkserver's would make a named semaphore, left to the resource tracker at the agent's exit)
    multiprocessing.set_start_method("fork", force=True)
    argv = [str(fds[int(value)]) if flag.endswith("-fd") and value.isdigit() and int(value) in fds else value
            for flag, value in zip(["", *argv[:-1]], argv)]
    sys.argv = ["vogs-cp", *argv]
    _name_process(f"vogs-cp {argv[2] if argv[1:2] == ['--cav'] else argv[0]}")
    _start_as_a_fresh_interpreter(env)
    from vogs_cp.cli import run_and_exit

    run_and_exit(argv)


def _start_as_a_fresh_interpreter(env: Mapping[str, str]) -> None:
    """What Python's start would do differently in this child than it did in the server: the PYTHONPATH
    entries the server lacks go on ``sys.path``, and the site hooks (``sitecustomize``, ``usercustomize``) run
    again, now with this child's ``sys.argv`` and environment (a hook that acts in one agent only, as the
    integration tests' do, acts in it)."""
    extra = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p and p not in sys.path]
    sys.path[1:1] = extra
    importlib.invalidate_caches()
    for name in ("sitecustomize", "usercustomize"):
        module = sys.modules.get(name)
        if module is not None:
            importlib.reload(module)
        elif extra:
            with contextlib.suppress(ImportError):
                importlib.import_module(name)


def _name_process(name: str) -> None:
    """The name `ps -o comm` and `top` show (15 bytes), instead of the server's: its command line stays the
    server's (``python -c 'from multiprocessing.forkserver import main; ...'``)."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None).prctl(_PR_SET_NAME, name.encode()[:15], 0, 0, 0)


class ForkedProcess:
    """The part of ``subprocess.Popen`` a launcher uses, over a forked child."""

    def __init__(self, process: multiprocessing.process.BaseProcess, args: Sequence[str]) -> None:
        self._process, self.args = process, list(args)
        self.pid: int = process.pid

    @property
    def returncode(self) -> int | None:
        return self._process.exitcode

    def poll(self) -> int | None:
        return self._process.exitcode

    def wait(self, timeout: float | None = None) -> int:
        self._process.join(timeout)
        code = self._process.exitcode
        if code is None:
            raise subprocess.TimeoutExpired(self.args, timeout)
        return code

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, sig)


def spawn_forked(argv: Sequence[str], *, log_path: Path, env: Mapping[str, str] | None = None,
                 pass_fds: Sequence[int] = ()) -> ForkedProcess:
    """``children.spawn``'s child (no prefix), forked from the server (started here if it is not yet)."""
    start_server()  # at once if it runs
    with open(log_path, "wb") as handle:
        fds = {fd: _Inherited(fd) for fd in pass_fds}
        process = _CONTEXT.Process(target=_child, args=(list(argv), child_env(env), _Inherited(handle.fileno()),
                                                        fds),
                                   name=f"vogs-cp {' '.join(argv[:3])}", daemon=True)
        process.start()
    return ForkedProcess(process, ["vogs-cp", *argv])
