"""Fusion modes of the ego: its own Gaussians and the received ones (all in the ego frame) -> one set."""

from __future__ import annotations

from collections.abc import Callable

import torch

from vogs_cp.errors import VogsCpError
from vogs_cp_core import Gaussians

FusionFn = Callable[[Gaussians, list[Gaussians]], Gaussians]


def single(own: Gaussians, received: list[Gaussians]) -> Gaussians:
    """Ignore what arrived: the single-agent baseline."""
    return own


def zero_shot(own: Gaussians, received: list[Gaussians]) -> Gaussians:
    """The paper's stacking: the union of the ego's and the received Gaussians."""
    return Gaussians.cat([own, *(g.to(own.device, own.dtype) for g in received)])


def make_fusion(mode: str) -> FusionFn:
    if mode == "single":
        return single
    if mode == "zero-shot":
        return zero_shot
    if mode == "learned":
        from vogs_cp.agents.training import load_fusion

        try:
            module = load_fusion(None).eval()
        except FileNotFoundError as exc:
            raise VogsCpError(f"--fusion learned needs a trained checkpoint: {exc}") from None

        def learned(own: Gaussians, received: list[Gaussians]) -> Gaussians:
            with torch.no_grad():
                return module(own, Gaussians.cat(received)) if received else own

        return learned
    raise VogsCpError(f"--fusion: unknown mode {mode!r} (single, zero-shot, learned)")
