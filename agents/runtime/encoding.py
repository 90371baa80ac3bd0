"""A vehicle's frames encoded on one worker thread, one frame ahead of the frame it is working on.

The compiled kernels and torch release the GIL, so encoding frame t + 1 overlaps the vehicle's
packaging (and, for an ego, its fusion and splatting) of frame t. One worker encodes the frames in
order, so an encoder's state (the oracle's cell size) evolves as it would inline and runs stay
deterministic. An ego's own splat sums are computed there too: they do not depend on what arrives.

A sender whose encoder works in two steps (``staged``: the learned one) computes only the image
features ahead; once its receivers' beacons say where their ROIs are, ``finish`` refines the anchors
that can reach one of them (``Sender.needed_anchors``), on the caller's thread. The packets are those
of the whole set: a Gaussian outside every ROI is culled anyway. In the default scenario a sender's
receivers' ROIs reach 22 to 89 % of its anchors as the vehicles close in.

Under the real-time clock an agent may hold a second, lighter encoder (``--fallback``): each frame is
queued with the one to encode it with, and what it made says which (``OwnFrame.fallback``).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor, wait
from dataclasses import dataclass

import torch

from vogs_cp.agents.runtime.ego import OwnFrame
from vogs_cp_core import Gaussians

log = logging.getLogger(__name__)


def lower_priority(nice: int) -> None:
    """Raise the calling thread's nice value by ``nice`` (Linux: per thread; elsewhere a no-op). Under the
    real-time clock an ego's own work has no packet deadline, while its senders' has: on a machine with
    fewer cores than busy threads, the senders' frames go first."""
    if nice <= 0 or not hasattr(os, "setpriority"):
        return
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + nice)
    except OSError as exc:  # not permitted or not supported: the run goes on at the default priority
        log.warning("cannot lower the priority of thread %s: %s", threading.current_thread().name, exc)


@dataclass(frozen=True)
class PendingFrame:
    """A staged frame's first step: its image features, waiting for the anchors to refine."""

    features: object  # the encoder's features(frame)
    features_wall_ms: float
    fallback: bool = False  # made by the fallback encoder (its finish refines them)


class EncodeAhead:
    def __init__(self, *, load: Callable[[int], object], encoder,
                 sums: Callable[[Gaussians, float], torch.Tensor] | None, name: str, staged: bool = False,
                 nice: int = 0, fallback=None) -> None:
        """load: frame index -> the dataset frame (scenarios.CavFrame); sums: the ego's own-splat function;
        staged: compute the features only (the encoder's ``features``), ``finish`` does the rest; nice: how
        much to lower the worker thread's priority (``lower_priority``); fallback: the lighter encoder a frame
        may be queued with (``start``)."""
        if staged and (sums is not None or not all(getattr(e, "staged", False) for e in (encoder, fallback)
                                                   if e is not None)):
            raise ValueError("EncodeAhead: staged encoding needs staged encoders and no own-splat sums")
        self._load, self._encoder, self._sums, self.staged = load, encoder, sums, staged
        self._fallback = fallback
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"encode-{name}",
                                        initializer=lower_priority, initargs=(nice,))
        self._futures: dict[int, Future] = {}

    def start(self, frame: int, *, fallback: bool = False) -> None:
        """Queue ``frame`` (once), to be encoded by the fallback encoder if ``fallback`` (and there is one)."""
        if frame not in self._futures:
            self._futures[frame] = self._pool.submit(self._encode, frame, fallback and self._fallback is not None)

    def done(self, frame: int) -> bool:
        """Whether ``frame`` was queued and its encoding is finished (the result waits in ``result``)."""
        future = self._futures.get(frame)
        return future is not None and future.done()

    def wait(self, frame: int, *, timeout_s: float) -> bool:
        """Queue ``frame`` if it is not, and wait at most ``timeout_s`` for it -> whether it is done."""
        self.start(frame)
        return wait([self._futures[frame]], timeout=timeout_s).not_done == set()

    def result(self, frame: int) -> tuple[object, OwnFrame | PendingFrame]:
        """(the dataset frame, this vehicle's own side of it or, staged, its PendingFrame); waits for the worker."""
        self.start(frame)
        return self._futures.pop(frame).result()

    def finish(self, pending: PendingFrame, select: torch.Tensor) -> OwnFrame:
        """A staged frame's Gaussians of the selected anchors (bool [P]), on this thread."""
        tic = time.perf_counter()
        encoded = (self._fallback if pending.fallback else self._encoder).finish(pending.features, select)
        encode_ms = pending.features_wall_ms + (time.perf_counter() - tic) * 1e3
        return OwnFrame(encoded.gaussians, encoded.empty_weight, encoded.radius_sigmas, None, encode_ms, 0.0,
                        encoded.vision_only, pending.fallback)

    def _encode(self, frame: int, fallback: bool) -> tuple[object, OwnFrame | PendingFrame]:
        cav_frame = self._load(frame)
        encoder = self._fallback if fallback else self._encoder
        tic = time.perf_counter()
        if self.staged:
            features = encoder.features(cav_frame)
            return cav_frame, PendingFrame(features, (time.perf_counter() - tic) * 1e3, fallback)
        encoded = encoder.encode(cav_frame)
        encode_ms = (time.perf_counter() - tic) * 1e3
        sums, sums_ms = None, 0.0
        if self._sums is not None:
            tic = time.perf_counter()
            sums = self._sums(encoded.gaussians, encoded.radius_sigmas)
            sums_ms = (time.perf_counter() - tic) * 1e3
        own = OwnFrame(encoded.gaussians, encoded.empty_weight, encoded.radius_sigmas, sums, encode_ms, sums_ms,
                       encoded.vision_only, fallback)
        return cav_frame, own

    def discard(self, frames) -> None:
        """Drop frames that will not be used (skipped): a queued one is not encoded at all."""
        for frame in frames:
            future = self._futures.pop(frame, None)
            if future is not None:
                future.cancel()

    def shutdown(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)
