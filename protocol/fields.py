"""The checks every payload codec applies to the Gaussian fields it sends and receives.

A decoded packet holds finite values, means inside the ROI, unit quaternions, scales in
[SCALE_MIN_M, SCALE_MAX_M], opacities and semantics in [0, 1]; a violation raises ``ProtocolError``
with a reason naming the field. Encoders apply the same checks to the values a receiver will see,
so a packet that encodes also decodes.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch

from vogs_cp.protocol.errors import ProtocolError
from vogs_cp_core import Gaussians

SCALE_MIN_M = 1e-4
SCALE_MAX_M = 100.0


def validate_fields(
    fields: tuple[np.ndarray, ...],
    roi_min: tuple[float, float, float],
    roi_max: tuple[float, float, float],
    *,
    codec: str,
) -> None:
    """fields: float32 arrays means [P,3], scales [P,3], rotations [P,4], opacities [P], semantics [P,13].

    The fast path is a few min / max reductions, which NaN poisons, so that it fails on NaN too;
    only a failure pays for finding the reason.
    """
    means, scales, rotations, opacities, semantics = fields
    if len(means) == 0:
        return
    lo, hi = np.asarray(roi_min), np.asarray(roi_max)
    # f16 rounds a mean on the ROI boundary by up to 2^-11 of its magnitude
    rel = 2.0**-10 if codec == "f16" else 1e-6
    tol = np.maximum(np.abs(lo), np.abs(hi)) * rel + 1e-5
    norm_tol = 4e-3 if codec == "f16" else 1e-3
    sq = np.einsum("ij,ij->i", rotations, rotations)  # [P], squared norms
    ok = (
        (means.min(axis=0) >= lo - tol).all()
        and (means.max(axis=0) <= hi + tol).all()
        and SCALE_MIN_M <= scales.min() <= scales.max() <= SCALE_MAX_M
        and (1 - norm_tol) ** 2 <= sq.min() <= sq.max() <= (1 + norm_tol) ** 2
        and 0.0 <= opacities.min() <= opacities.max() <= 1.0
        and 0.0 <= semantics.min() <= semantics.max() <= 1.0
    )
    if not ok:
        diagnose(fields, roi_min, roi_max, tol, norm_tol)


def diagnose(fields, roi_min, roi_max, tol, norm_tol) -> None:
    """Raise the ProtocolError that names the first failed check of ``validate_fields``."""
    means, scales, rotations, opacities, semantics = fields
    for name, arr in zip(("means", "scales", "rotations", "opacities", "semantics"), fields):
        if not np.isfinite(arr).all():
            raise ProtocolError(reason="nonfinite", message=f"Gaussian {name} hold non-finite values")
    outside = ((means < np.asarray(roi_min) - tol) | (means > np.asarray(roi_max) + tol)).any(axis=1)
    if outside.any():
        i = int(np.argmax(outside))
        raise ProtocolError(
            reason="roi",
            message=f"Gaussian {i} mean {means[i].tolist()} lies outside the ROI {roi_min}..{roi_max}",
        )
    if (scales < SCALE_MIN_M).any() or (scales > SCALE_MAX_M).any():
        raise ProtocolError(
            reason="scale",
            message=f"Gaussian scales span [{scales.min():.3g}, {scales.max():.3g}] m, outside [{SCALE_MIN_M}, {SCALE_MAX_M}]",
        )
    norms = np.sqrt((rotations.astype(np.float64) ** 2).sum(axis=1))
    if (np.abs(norms - 1.0) > norm_tol).any():
        raise ProtocolError(
            reason="rotation",
            message=f"Gaussian rotations are not unit quaternions (norm up to {norms.max():.4g})",
        )
    if (opacities < 0).any() or (opacities > 1).any():
        raise ProtocolError(reason="opacity", message="Gaussian opacities must lie in [0, 1]")
    raise ProtocolError(reason="semantics", message="Gaussian semantics must lie in [0, 1]")


def fields_numpy(g: Gaussians) -> tuple[np.ndarray, ...]:
    return tuple(np.ascontiguousarray(t.detach().to("cpu", torch.float32).numpy()) for t in g.as_tuple())


def tensors(fields) -> list[torch.Tensor]:
    """Zero-copy tensors of numpy arrays; views of the received bytes are read-only by design, which
    torch warns about (the warning is silenced here only, not for the process)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
        return [torch.from_numpy(a) for a in fields]


def to_gaussians(fields: tuple[np.ndarray, ...]) -> Gaussians:
    return Gaussians(*tensors(fields))
