"""A vehicle's frames encoded on one worker thread, one frame ahead of the frame it is working on.

The compiled kernels and torch release the GIL, so encoding frame t + 1 overlaps the vehicle's
packaging (and, for an ego, its fusion and splatting) of frame t. One worker encodes the frames in
order, so an encoder's state (the oracle's cell size) evolves as it would inline and runs stay
deterministic. An ego's own splat sums are computed there too: they do not depend on what arrives.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor, wait

import torch

from vogs_cp.agents.runtime.ego import OwnFrame
from vogs_cp_core import Gaussians


class EncodeAhead:
    def __init__(self, *, load: Callable[[int], object], encoder,
                 sums: Callable[[Gaussians, float], torch.Tensor] | None, name: str) -> None:
        """load: frame index -> the dataset frame (scenarios.CavFrame); sums: the ego's own-splat function."""
        self._load, self._encoder, self._sums = load, encoder, sums
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"encode-{name}")
        self._futures: dict[int, Future] = {}

    def start(self, frame: int) -> None:
        """Queue ``frame`` (once)."""
        if frame not in self._futures:
            self._futures[frame] = self._pool.submit(self._encode, frame)

    def wait(self, frame: int, *, timeout_s: float) -> bool:
        """Queue ``frame`` if it is not, and wait at most ``timeout_s`` for it -> whether it is done."""
        self.start(frame)
        return wait([self._futures[frame]], timeout=timeout_s).not_done == set()

    def result(self, frame: int) -> tuple[object, OwnFrame]:
        """(the dataset frame, this vehicle's own side of it); waits for the worker."""
        self.start(frame)
        return self._futures.pop(frame).result()

    def _encode(self, frame: int) -> tuple[object, OwnFrame]:
        cav_frame = self._load(frame)
        tic = time.perf_counter()
        encoded = self._encoder.encode(cav_frame)
        encode_ms = (time.perf_counter() - tic) * 1e3
        sums, sums_ms = None, 0.0
        if self._sums is not None:
            tic = time.perf_counter()
            sums = self._sums(encoded.gaussians, encoded.radius_sigmas)
            sums_ms = (time.perf_counter() - tic) * 1e3
        own = OwnFrame(encoded.gaussians, encoded.empty_weight, encoded.radius_sigmas, sums, encode_ms, sums_ms,
                       encoded.vision_only)
        return cav_frame, own

    def discard(self, frames) -> None:
        """Drop frames that will not be used (skipped): a queued one is not encoded at all."""
        for frame in frames:
            future = self._futures.pop(frame, None)
            if future is not None:
                future.cancel()

    def shutdown(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)
