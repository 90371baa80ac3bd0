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

With a fallback checkpoint (``--fallback``, agents/checkpoints.py) the first step down is not a stride but
the fallback: the agent encodes every frame with the lighter model, and only while it is still late does it
skip frames. The steps are levels: 0 the run's checkpoint at stride 1, 1 the fallback at stride 1, k the
fallback at stride k (without a fallback, level k is stride k + 1). An ego sheds no frame by choice (its
encoder skips frames it cannot take anyway) but steps to its fallback the same way, ``max_stride`` 1: its own
Gaussians done after the frame's deadline are its late frames.
"""

from __future__ import annotations

from dataclasses import dataclass

MAX_STRIDE = 4  # a sender takes at least 1 frame in 4
ALPHA = 0.3  # weight of the newest frame in the late share
PROBE_AFTER = 8  # frames in a row in time before a smaller stride is tried
MAX_PROBE_AFTER = 32


@dataclass
class LoadShedder:
    """The level of one agent: its stride (1: every frame) and whether it is on its fallback."""

    phase: int = 0  # this sender's place among the run's senders
    stride: int = 1
    fallback: bool = False  # a lighter checkpoint to step to before any stride (--fallback)
    max_stride: int = MAX_STRIDE  # 1: an ego, which only steps to its fallback
    on_fallback: bool = False  # the frames it takes are encoded with the fallback
    late_share: float = 0.0  # at the present level
    in_time: int = 0  # frames in a row in time at the present level
    probe_after: int = PROBE_AFTER
    probing: bool = False  # the present level is a try of a lower one

    @property
    def level(self) -> int:
        """0: the run's checkpoint, every frame; each step up is the fallback, then the next stride."""
        return self.stride - 1 + int(self.on_fallback)

    @property
    def max_level(self) -> int:
        return self.max_stride - 1 + int(self.fallback)

    def takes(self, frame: int) -> bool:
        """Whether this sender encodes ``frame`` at its present stride."""
        return (frame + self.phase) % self.stride == 0

    def record(self, *, done_ms: float, deadline_ms: float) -> None:
        """One encoded frame at the present level: its packets (an ego: its own Gaussians) were done
        ``done_ms`` (simulated ms) after its capture (or were dropped then for being past the deadline)."""
        late = done_ms > deadline_ms
        self.late_share += ALPHA * (float(late) - self.late_share)
        self.in_time = 0 if late else self.in_time + 1
        if self.late_share > 0.5 and self.level < self.max_level:
            if self.probing:  # the lower level did not hold: wait longer before the next try
                self.probe_after = min(2 * self.probe_after, MAX_PROBE_AFTER)
            self._move(self.level + 1, probing=False)
        elif self.level > 0 and self.in_time >= self.probe_after:
            if self.probing:  # the last try held: the load went
                self.probe_after = PROBE_AFTER
            self._move(self.level - 1, probing=True)
        elif self.probing and self.in_time >= self.probe_after:
            self.probing, self.probe_after = False, PROBE_AFTER

    def _move(self, level: int, *, probing: bool) -> None:
        if self.fallback:
            self.on_fallback, self.stride = level > 0, max(1, level)
        else:
            self.stride = level + 1
        self.late_share, self.in_time, self.probing = 0.0, 0, probing

    def reason(self) -> str:
        return (f"encode: shed (this sender takes 1 frame in {self.stride} while its packets come after the "
                f"deadline)")
