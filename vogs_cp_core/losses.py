"""Training losses of semantic occupancy: class-weighted cross-entropy plus Lovász-softmax.

Labels follow the project's convention: label k + 1 is channel k (labels 1..13 -> channels 0..12, 13
is empty) and label 0 (unknown) is ignored. The total, as in the reference code, is
``ce_weight * CE + lovasz_weight * Lovász`` with ce_weight 10 and lovasz_weight 1.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from vogs_cp_core.gaussians import NUM_CLASSES

# The reference code's manual CE weights for labels 1..13 (the last, 0.5, is empty). The reference lists
# 14 values for its 14 labels 0..13; its label 0 is our masked unknown, so its first value (0.9622) is
# dropped. The CE is a weighted mean, so the reference's rescaling of the weights to sum to 14 cancels.
REFERENCE_CLASS_WEIGHTS: tuple[float, ...] = (
    1.0117, 1.0253, 0.8993, 1.1496, 0.8413, 0.9092, 0.9600, 0.9374, 1.0025, 1.0226, 1.4045, 1.3744, 0.5,
)  # fmt: skip


def _valid_channels(
    labels: Tensor, *, num_channels: int, ignore: Sequence[int], first_label: int
) -> tuple[Tensor, Tensor]:
    """labels [N] -> (mask of kept elements [N], channel index [M] of the kept ones)."""
    if labels.dtype.is_floating_point or labels.dtype == torch.bool:
        raise TypeError(f"labels must hold integer labels, got {labels.dtype}")
    labels = labels.long()
    keep = torch.ones_like(labels, dtype=torch.bool)
    for label in ignore:
        keep &= labels != label
    channels = labels[keep] - first_label
    if channels.numel() and (channels.min() < 0 or channels.max() >= num_channels):
        bad = labels[keep][(channels < 0) | (channels >= num_channels)][0].item()
        raise ValueError(
            f"label {bad} is neither ignored {tuple(ignore)} nor in {first_label}..{first_label + num_channels - 1}"
        )
    return keep, channels


def _check_flat(name: str, values: Tensor, labels: Tensor) -> None:
    if values.dim() != 2 or labels.dim() != 1 or values.shape[0] != labels.shape[0]:
        raise ValueError(
            f"{name} must be [N, C] with labels [N], got {list(values.shape)} and {list(labels.shape)}"
        )


def lovasz_softmax(
    probs: Tensor,  # [N, C]
    labels: Tensor,  # [N]
    *,
    ignore: Sequence[int] = (0,),
    classes: str | Sequence[int] = "present",
    first_label: int = 1,
) -> Tensor:
    """Lovász-softmax loss (Berman et al. 2018) of class probabilities -> scalar.

    probs [N, C] rows of class probabilities; labels [N], channel c is label first_label + c; elements
    whose label is in ``ignore`` are dropped. ``classes``: "present" averages over the classes present in
    the kept labels, "all" over all C, or a sequence of labels. With no class to average, the loss is 0.
    """
    _check_flat("lovasz_softmax probs", probs, labels)
    keep, target = _valid_channels(
        labels, num_channels=probs.shape[1], ignore=ignore, first_label=first_label
    )
    probs = probs[keep]  # [M, C]
    if classes == "present":
        chosen = torch.unique(target).tolist()
    elif classes == "all":
        chosen = list(range(probs.shape[1]))
    elif isinstance(classes, str):
        raise ValueError(
            f"lovasz_softmax classes must be 'present', 'all' or a list of labels, got {classes!r}"
        )
    else:
        chosen = [int(label) - first_label for label in classes]
        if any(c < 0 or c >= probs.shape[1] for c in chosen):
            raise ValueError(
                f"lovasz_softmax classes {list(classes)} must be labels in "
                f"{first_label}..{first_label + probs.shape[1] - 1}"
            )
    if probs.shape[0] == 0 or not chosen:
        return probs.sum() * 0.0
    losses = []
    for c in chosen:
        fg = (target == c).to(probs.dtype)  # [M]
        errors = (fg - probs[:, c]).abs()
        errors_sorted, perm = torch.sort(errors, descending=True)
        losses.append(torch.dot(errors_sorted, _lovasz_grad(fg[perm])))
    return torch.stack(losses).mean()


def _lovasz_grad(fg_sorted: Tensor) -> Tensor:
    """Gradient of the Lovász extension of the Jaccard loss at the sorted errors. fg_sorted [M] -> [M]."""
    gts = fg_sorted.sum()
    intersection = gts - fg_sorted.cumsum(0)
    union = gts + (1.0 - fg_sorted).cumsum(0)
    jaccard = 1.0 - intersection / union
    return torch.cat((jaccard[:1], jaccard[1:] - jaccard[:-1]))


def weighted_cross_entropy(
    logits: Tensor,  # [N, C]
    labels: Tensor,  # [N]
    *,
    class_weights: Sequence[float] | Tensor | None = REFERENCE_CLASS_WEIGHTS,
    ignore: Sequence[int] = (0,),
    first_label: int = 1,
) -> Tensor:
    """Class-weighted cross-entropy -> scalar: sum_n w_{y_n} CE_n / sum_n w_{y_n} over kept elements.

    logits [N, C]; labels [N] (channel c is label first_label + c; labels in ``ignore`` are dropped);
    class_weights [C] or None for equal weights. With nothing kept, the loss is 0.
    """
    _check_flat("weighted_cross_entropy logits", logits, labels)
    keep, target = _valid_channels(
        labels, num_channels=logits.shape[1], ignore=ignore, first_label=first_label
    )
    weight = None
    if class_weights is not None:
        weight = torch.as_tensor(class_weights, dtype=logits.dtype, device=logits.device)
        if weight.shape != (logits.shape[1],):
            raise ValueError(f"class_weights must hold {logits.shape[1]} values, got {list(weight.shape)}")
    if target.numel() == 0:
        return logits.sum() * 0.0
    return F.cross_entropy(logits[keep], target, weight=weight, reduction="mean")


def occupancy_loss(
    logits: Tensor,  # [X, Y, Z, 13] or [B, X, Y, Z, 13]
    gt_labels: Tensor,  # [X, Y, Z] or [B, X, Y, Z]
    *,
    ce_weight: float = 10.0,
    lovasz_weight: float = 1.0,
    class_weights: Sequence[float] | Tensor | None = REFERENCE_CLASS_WEIGHTS,
    ignore_labels: Sequence[int] = (0,),
    lovasz_extra_ignore: Sequence[int] = (),
) -> Tensor:
    """ce_weight * weighted CE(logits) + lovasz_weight * Lovász-softmax(softmax(logits)) -> scalar.

    Label k + 1 is channel k; voxels whose GT is in ``ignore_labels`` are dropped from both terms.
    ``lovasz_extra_ignore`` drops more labels from the Lovász term only (the GaussianFormer reference
    code drops the empty label there: pass (13,) to reproduce it).
    """
    if logits.shape[-1] != NUM_CLASSES or tuple(logits.shape[:-1]) != tuple(gt_labels.shape):
        raise ValueError(
            f"occupancy_loss logits must be [..., X, Y, Z, {NUM_CLASSES}] over gt_labels [..., X, Y, Z], "
            f"got {list(logits.shape)} and {list(gt_labels.shape)}"
        )
    flat_logits = logits.reshape(-1, NUM_CLASSES)  # [N, 13]
    flat_labels = gt_labels.reshape(-1)  # [N]
    ce = weighted_cross_entropy(flat_logits, flat_labels, class_weights=class_weights, ignore=ignore_labels)
    lovasz_ignore = (*ignore_labels, *lovasz_extra_ignore)
    lovasz = lovasz_softmax(flat_logits.softmax(dim=-1), flat_labels, ignore=lovasz_ignore)
    return ce_weight * ce + lovasz_weight * lovasz
