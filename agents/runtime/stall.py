"""A wait that says when it lasts: a vehicle or the launcher that has waited ``STALL_WARN_S`` for
something logs what and for how long, again every ``STALL_WARN_S``, and the first time also the
stacks of all its threads, so a run that hangs says where in every process's log.
"""

from __future__ import annotations

import faulthandler
import logging
import sys
import time
from dataclasses import dataclass, field

from vogs_cp.lifeline import stderr_is_a_file

STALL_WARN_S = 60.0  # far above a frame's work under load (a learned frame on 2 busy cores: a few s)


@dataclass
class StallWatch:
    what: str  # what is waited for, as the warning says it ("clock tick 3", ...)
    every_s: float = STALL_WARN_S
    start_s: float = field(default_factory=time.monotonic)
    warnings: int = 0

    def check(self, now_s: float | None = None) -> float | None:
        """The seconds waited when a warning is due (it is then counted), else None."""
        waited = (time.monotonic() if now_s is None else now_s) - self.start_s
        if waited < (self.warnings + 1) * self.every_s:
            return None
        self.warnings += 1
        return waited


def report_stall(log: logging.Logger, who: str, watch: StallWatch, waited_s: float, *, stacks_to=None) -> None:
    """Log that ``who`` has waited ``waited_s`` for ``watch.what``; the first time, every thread's stack
    goes to ``stacks_to`` (default stderr, the process's log in a run) when it is a real file."""
    log.warning("%s has waited %.0f s for %s", who, waited_s, watch.what)
    if watch.warnings != 1:
        return
    if stacks_to is not None:
        faulthandler.dump_traceback(file=stacks_to, all_threads=True)
    elif stderr_is_a_file():
        faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
    else:
        log.warning("%s: no stderr file to print the threads' stacks to", who)
