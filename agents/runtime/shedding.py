"""Load shedding of a sender under the real-time clock: when its packets keep coming late, it sends
only 1 frame in k, interleaved with the other senders, so that what the cores can carry arrives in
time instead of every sender's packet of every frame arriving late.

A sender's packet is late when its Gaussians are done after the frame's deadline. On 2 cores with four
senders that each need about 40 ms of CPU a frame, every sender encoded every frame and almost every
packet came 30-90 ms past the 100 ms deadline (1 of 40 fused). A sender with stride k encodes frame t
only if ``(t + phase) % k == 0``, ``phase`` its place among the run's senders, so at stride 2 half of
the senders take the even frames and half the odd ones, and each frame's CPU is about halved.

The stride follows the share of late frames at the present stride (an exponential average,
``ALPHA`` for the newest): over a half, the stride grows by one (and the share starts again at 0),
so a sender late in 2 frames in a row moves on, while one late 1 frame in 4 keeps every frame
(more of its packets come in time that way). After ``PROBE_AFTER`` frames in a row in time it tries
the next smaller stride, the load may have gone; a try that fails (it grows back before the same
number of frames) doubles the wait for the next, up to ``MAX_PROBE_AFTER``. No decision depends on
another process.
"""

from __future__ import annotations

from dataclasses import dataclass

MAX_STRIDE = 4  # a sender takes at least 1 frame in 4
ALPHA = 0.3  # weight of the newest frame in the late share
PROBE_AFTER = 8  # frames in a row in time before a smaller stride is tried
MAX_PROBE_AFTER = 32


@dataclass
class LoadShedder:
    """The stride of one sender (1: every frame)."""

    phase: int = 0  # this sender's place among the run's senders
    stride: int = 1
    late_share: float = 0.0  # at the present stride
    in_time: int = 0  # frames in a row in time at the present stride
    probe_after: int = PROBE_AFTER
    probing: bool = False  # the present stride is a try of a smaller one

    def takes(self, frame: int) -> bool:
        """Whether this sender encodes ``frame`` at its present stride."""
        return (frame + self.phase) % self.stride == 0

    def record(self, *, done_ms: float, deadline_ms: float) -> None:
        """One encoded frame at the present stride: its packets were done ``done_ms`` (simulated ms) after
        its capture (or were dropped then for being past the deadline)."""
        late = done_ms > deadline_ms
        self.late_share += ALPHA * (float(late) - self.late_share)
        self.in_time = 0 if late else self.in_time + 1
        if self.late_share > 0.5 and self.stride < MAX_STRIDE:
            if self.probing:  # the smaller stride did not hold: wait longer before the next try
                self.probe_after = min(2 * self.probe_after, MAX_PROBE_AFTER)
            self._move(self.stride + 1, probing=False)
        elif self.stride > 1 and self.in_time >= self.probe_after:
            if self.probing:  # the last try held: the load went
                self.probe_after = PROBE_AFTER
            self._move(self.stride - 1, probing=True)
        elif self.probing and self.in_time >= self.probe_after:
            self.probing, self.probe_after = False, PROBE_AFTER

    def _move(self, stride: int, *, probing: bool) -> None:
        self.stride, self.late_share, self.in_time, self.probing = stride, 0.0, 0, probing

    def reason(self) -> str:
        return (f"encode: shed (this sender takes 1 frame in {self.stride} while its packets come after the "
                f"deadline)")
