"""Shared helpers for tests that start processes or open Zenoh sessions.

Fixtures:
- ``free_tcp_port``: an unused TCP port on 127.0.0.1.
- ``processes``: a ``ProcessGroup`` that starts subprocesses and always stops them by PID at teardown
  (SIGTERM, then SIGKILL after a timeout); each process's output goes to ``tmp_path/<name>.log``.
- ``shipped_checkpoint_path``: agents/weights/vogs_cp.pt; the test fails (never skips) when it is missing.
- ``zenoh_shm_guard``: (implied by ``processes``) removes the ``/dev/shm/*.zenoh`` files created during the test (before/after
  comparison); ``zenoh_shm_guard.new_files()`` lists them for tests that assert there are none.

Plain helpers live in ``proc_helpers`` (``from proc_helpers import ...``): ``vogs_cp_argv``,
``child_env``, ``managed_process``, ``stop_process``, ``wait_until``, ``ProcessGroup``, ``ShmGuard``.
"""

from __future__ import annotations

import logging
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest
from proc_helpers import ProcessGroup, ShmGuard

from vogs_cp.broker.zenoh_config import free_port

log = logging.getLogger("tests")


_SESSION_CACHE: tempfile.TemporaryDirectory | None = None


def pytest_sessionstart(session: pytest.Session) -> None:
    """The session's own XDG cache (the readers' caches of the many datasets tests write would pile up in the
    user's), then compile (or load from numba's cache, which stays where it is) the kernels every vehicle
    process runs, once, before any test starts processes: on a fresh clone the first run's agents would
    otherwise each compile them at the same time (the suite ran 10 min 07 s on a fresh clone, 8 min 24 s
    with the cache there)."""
    global _SESSION_CACHE
    _SESSION_CACHE = tempfile.TemporaryDirectory(prefix="vogs-cp-tests-xdg-")
    os.environ["XDG_CACHE_HOME"] = _SESSION_CACHE.name
    from vogs_cp.agents.runtime.ego import warm_up_scoring
    from vogs_cp_core import _encoder_numba, _neighbors_numba

    _encoder_numba.warm_up(threads=1)
    _neighbors_numba.warm_up()
    warm_up_scoring()


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    if _SESSION_CACHE is not None:
        _SESSION_CACHE.cleanup()


@pytest.fixture(scope="session")
def shipped_checkpoint_path() -> Path:
    """The shipped checkpoint. The repository holds it, so a missing one is a broken build: the test fails."""
    from vogs_cp.agents.checkpoints import shipped_checkpoint

    path = shipped_checkpoint()
    if path is None:
        pytest.fail("no checkpoint shipped (agents/weights/vogs_cp.pt is in the repository): the build is broken")
    return path


@pytest.fixture
def free_tcp_port() -> int:
    return free_port()


@pytest.fixture
def processes(tmp_path: Path, zenoh_shm_guard: ShmGuard) -> Iterator[ProcessGroup]:
    # Depends on the shm guard so that its clean-up runs after every process has stopped.
    group = ProcessGroup(tmp_path)
    try:
        yield group
    finally:
        group.close()


@pytest.fixture
def zenoh_shm_guard() -> Iterator[ShmGuard]:
    guard = ShmGuard()
    yield guard
    removed = guard.remove_new_files()
    if removed:
        log.warning("removed %d /dev/shm zenoh files left by the test: %s", len(removed), removed)
