"""CPU time of a run's processes over its frames: where the cores went, process by process.

The launcher reads the user + system CPU time of each child it started on this machine
(``/proc/<pid>/stat``, Linux; elsewhere nothing is measured; an agent started through ssh and the like
is left out) when every agent is ready and again after each frame the egos close, keeping the last
reading of each process (an agent that exits after its last frame keeps its reading from just before).
The difference divided by the frames is the CPU a frame cost that process, in milliseconds: on a machine
with C cores a virtual-clock run cannot pass a real-time factor of C x 100 ms / (their sum).
"""

from __future__ import annotations

import os
import platform
from collections.abc import Mapping

_TICKS_PER_S = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") and "SC_CLK_TCK" in os.sysconf_names else 100


def process_cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of process ``pid`` so far (its threads, not its children); None where
    it cannot be read (no /proc, or the process is gone)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as handle:
            stat = handle.read()
    except OSError:
        return None
    # The command name (field 2) is in parentheses and may hold spaces: fields 14 and 15 follow the last ")".
    fields = stat[stat.rfind(b")") + 2:].split()
    try:
        return (int(fields[11]) + int(fields[12])) / _TICKS_PER_S
    except (IndexError, ValueError):
        return None


# The widest vector extension a CPU has, by its /proc/cpuinfo flag, widest first: torch's CPU kernels and
# the compiled ones use the widest there is, so machines of one kind can differ in speed by it.
_VECTOR_FLAGS = (("avx512f", "AVX-512"), ("avx2", "AVX2"), ("avx", "AVX"), ("sse4_2", "SSE4.2"))


def machine() -> dict[str, object]:
    """What CPU figures were measured on: ``cpu`` (the model name, Linux's /proc/cpuinfo; elsewhere what
    platform says), ``vector`` (its widest vector extension, None where unknown) and ``cores`` (those this
    process may run on). Machines of one kind differ: figures of two machines compare only as ratios."""
    name, flags = None, set()
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as handle:
            for line in handle:
                key, _, value = line.partition(":")
                if key.strip() == "model name" and name is None:
                    name = value.strip()
                elif key.strip() == "flags" and not flags:
                    flags = set(value.split())
                if name is not None and flags:
                    break
    except OSError:
        pass
    vector = next((label for flag, label in _VECTOR_FLAGS if flag in flags), None)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {"cpu": name or platform.processor() or platform.machine() or "unknown", "vector": vector, "cores": cores}


class CpuMeter:
    """start(pids) when the frames begin, update(pids) after each frame, per_frame_ms(n) at the end."""

    def __init__(self) -> None:
        self._start: dict[str, float] = {}
        self._last: dict[str, float] = {}

    def start(self, pids: Mapping[str, int]) -> None:
        self._start = {name: cpu for name, pid in pids.items() if (cpu := process_cpu_s(pid)) is not None}
        self._last = dict(self._start)

    def update(self, pids: Mapping[str, int]) -> None:
        for name, pid in pids.items():
            if name in self._start and (cpu := process_cpu_s(pid)) is not None:
                self._last[name] = cpu

    def per_frame_ms(self, n_frames: int) -> dict[str, float] | None:
        """Process name -> CPU milliseconds per frame between start and the last update (None: nothing
        was measured)."""
        if not self._start or n_frames < 1:
            return None
        return {name: round((self._last[name] - self._start[name]) / n_frames * 1e3, 1) for name in sorted(self._start)}
