"""Child processes that die with their parent: a launcher killed by any signal (SIGKILL included) takes its
broker and agents with it, instead of leaving them running on their own.

The parent puts its pid into the child's environment (``PARENT_ENV``); the child's command line entry point
calls ``die_with_parent()`` first thing: Linux's ``prctl(PR_SET_PDEATHSIG, SIGTERM)`` has the kernel send it
SIGTERM when the parent thread dies, and the parent's pid is checked afterwards, so a parent that died
before the call is noticed too. Elsewhere, or without the variable, it does nothing.

A process started through ``--host-prefix`` (``ssh host-b``) is no child of the launcher's: no PDEATHSIG, and
the launcher's stop by pid reaches only the ssh client. So the broker and every agent also watch the launcher
on Zenoh (``LauncherWatch``): its liveliness token going, or its signed end of the run (a Stats of role
``END_ROLE``), stops them.

Every process also says where it is stuck when asked: ``stacks_on_sigusr1()`` has ``kill -USR1 <pid>``
print all its threads' stacks on stderr (a process's log in a run). ``PauseWatch`` tells when a process was
paused (SIGSTOP, a debugger) and for how long: what an agent's session lost to Zenoh's lease is explained by.
"""

from __future__ import annotations

import ctypes
import faulthandler
import io
import os
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable

PARENT_ENV = "VOGS_CP_DIE_WITH"
# what stops a run's process as a stop (a closed terminal's SIGHUP as SIGTERM); an agent stopped so before its
# last frame exits 128 + the signal, as a shell reports it
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)
_PR_SET_PDEATHSIG = 1
# the launcher's Stats (on stats/launcher, frame 0, signed like its start) that ends the run for every process
END_ROLE = "end"
# the launcher's Stats (on stats/launcher, after each virtual-clock tick) that says which frame it ticked and when,
# on its wall clock: a rejoining agent, a fresh process without replay state, takes no tick below the newest frame
# of a fresh one (an old genuine tick replayed to it would pass its checks)
TICKED_ROLE = "ticked"
TICKED_FRESH_S = 5.0  # a ticked Stats older than this (or this far ahead: another host's clock) is not taken
LAUNCHER_ENDED = "the launcher ended the run"
LAUNCHER_GONE = ("the launcher left the run (its liveliness token went: it ended, died, or nothing came from it for "
                 "longer than Zenoh's lease)")


def die_with_parent() -> None:
    parent = os.environ.pop(PARENT_ENV, None)
    if parent is None or not sys.platform.startswith("linux"):
        return
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) != 0:
        return  # not permitted here: the parent's own clean-up still stops us
    if os.getppid() != int(parent):
        os.kill(os.getpid(), signal.SIGTERM)  # the parent is already gone


def stderr_is_a_file() -> bool:
    """Whether sys.stderr has a file descriptor (not so when a CLI runs in-process with stderr captured)."""
    try:
        sys.stderr.fileno()
    except (AttributeError, ValueError, io.UnsupportedOperation):
        return False
    return True


def stacks_on_sigusr1() -> None:
    """`kill -USR1 <pid>` prints every thread's stack on stderr: how a stuck agent or broker says where it
    waits (the integration tests do it before they stop a run that hangs). Nothing where stderr is no file."""
    if stderr_is_a_file():
        faulthandler.register(signal.SIGUSR1, file=sys.stderr, all_threads=True)


class LauncherWatch:
    """Whether the launcher of this process's run is still there, told from any thread: its liveliness token
    ``alive/launcher`` went (``token(False)``), or it published the run's end (``ended()``; or ``stats(payload)``
    for a message on ``stats/launcher`` that ``is_end`` checks later, on the thread that reads ``left``, so a Zenoh
    callback does no signature check). ``left`` is why (``LAUNCHER_ENDED`` or ``LAUNCHER_GONE``), None while the
    launcher is there or has not come yet; once left, it stays left. ``left_at``: when (``time.monotonic``)."""

    PENDING = 8  # messages on stats/launcher kept for ``is_end`` (the launcher puts two a run: start, end)

    def __init__(self, is_end: Callable[[bytes], bool] | None = None) -> None:
        self._is_end = is_end
        self._pending: deque[bytes] = deque(maxlen=self.PENDING)
        self._lock = threading.Lock()
        self._callbacks: list[Callable[[], None]] = []
        self.seen = False  # its token has been seen
        self._left: str | None = None
        self.left_at: float | None = None

    def on_left(self, callback: Callable[[], None]) -> None:
        """Call ``callback`` (from the thread that notices) once the launcher has left; at once if it has."""
        with self._lock:
            self._callbacks.append(callback)
            gone = self._left is not None
        if gone:
            callback()

    def token(self, joined: bool) -> None:
        if joined:
            self.seen = True
        else:
            self._leave(LAUNCHER_GONE)

    def ended(self) -> None:
        self._leave(LAUNCHER_ENDED)

    def stats(self, payload: bytes) -> None:
        self._pending.append(payload)

    @property
    def left(self) -> str | None:
        while self._is_end is not None:
            try:
                payload = self._pending.popleft()
            except IndexError:
                break
            if self._is_end(payload):
                self.ended()
        return self._left

    def _leave(self, why: str) -> None:
        with self._lock:
            if self._left is not None:
                return
            self._left, self.left_at = why, time.monotonic()
            callbacks = list(self._callbacks)
        for callback in callbacks:
            callback()


class PauseWatch:
    """When this process was last paused (stopped by SIGSTOP or a debugger, a frozen machine) and for how long: a
    daemon thread wakes every ``tick_s`` and takes a gap of over ``min_gap_s`` between two wakes for a pause when
    the process used almost no CPU meanwhile (the monotonic clock runs on while a process is stopped; a thread
    held up by another that keeps the GIL, an import, sees the process's CPU time run on)."""

    def __init__(self, *, tick_s: float = 0.25, min_gap_s: float = 2.0, busy_share: float = 0.25) -> None:
        self.tick_s, self.min_gap_s, self.busy_share = tick_s, min_gap_s, busy_share
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.beat_at = time.monotonic()  # the thread's last wake
        self.last: tuple[float, float] | None = None  # (monotonic time it went on, seconds it was paused)

    def start(self) -> PauseWatch:
        self._thread = threading.Thread(target=self._beat, name="pause-watch", daemon=True)
        self._thread.start()
        return self

    def _beat(self) -> None:
        before, cpu_before = time.monotonic(), time.process_time()
        while not self._stop.wait(self.tick_s):
            now, cpu = time.monotonic(), time.process_time()
            gap = now - before - self.tick_s
            if gap > self.min_gap_s and cpu - cpu_before < self.busy_share * gap:
                self.last = (now, gap)
            before, cpu_before = now, cpu
            self.beat_at = now

    def pause_before(self, moment: float, *, within_s: float = 5.0) -> float | None:
        """Seconds of the last pause if it ended at most ``within_s`` before ``moment`` (or after it), else None.
        Waits (a few ticks at most) for the thread's first wake after ``moment``: on a resume, it may wake after
        whoever asks."""
        deadline = time.monotonic() + 3 * self.tick_s
        while self.beat_at < moment and time.monotonic() < deadline:
            time.sleep(self.tick_s / 5)
        last = self.last
        if last is None or last[0] < moment - within_s:
            return None
        return last[1]

    def stop(self) -> None:
        self._stop.set()
