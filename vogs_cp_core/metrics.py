"""Semantic occupancy scores: per-class IoU, mIoU, geometric IoU and BEV IoU, accumulated over frames.

Counts (not per-frame averages) are accumulated over the whole evaluated set, inside the mask GT != 0,
as MonoScene / CoHFF do. A class that is absent from both the ground truth and the prediction has no
IoU: it is reported as ``None`` and listed under ``"absent"``, and it is left out of the mIoU (the
GaussianFormer reference code scores such a class 1, which inflates mIoU).

BEV (paper, BEV segmentation): each (x, y) column of the grid gets one label, ``vehicle`` if any of its
voxels is 8, else ``road`` if any is 5, else ``other`` if any is occupied (1..12), else none. The unknown
mask is applied voxel by voxel before the projection: a column's prediction and ground truth are both
built from the voxels of that column whose GT != 0 only, and a column counts only if it has at least
one such voxel. So a prediction is never scored on space that the ground truth does not know.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

VEHICLE_LABEL = 8
ROAD_LABEL = 5
BEV_CLASSES = ("vehicle", "road", "other")  # BEV codes 1, 2, 3; code 0 is "no occupied voxel"


class OccupancyMetric:
    """Accumulates a confusion matrix of semantic labels and a BEV confusion matrix over many frames.

    Labels: ``ignore_label`` (0, unknown) is masked out, 1..num_classes-1 are the semantic classes,
    ``empty_label`` (13) is free space. Inputs are integer label grids [X, Y, Z] or batched [..., X, Y, Z];
    the last axis is height, so every other voxel index names a BEV column.
    """

    def __init__(self, num_classes: int = 13, ignore_label: int = 0, empty_label: int = 13) -> None:
        if num_classes < 2:
            raise ValueError(
                f"OccupancyMetric num_classes must be >= 2 (classes plus empty), got {num_classes}"
            )
        if empty_label != num_classes:
            raise ValueError(
                f"OccupancyMetric empty_label must be the last label num_classes={num_classes}, got {empty_label}"
            )
        if ignore_label in range(1, num_classes + 1):
            raise ValueError(
                f"OccupancyMetric ignore_label {ignore_label} collides with a class label 1..{num_classes}"
            )
        self.num_classes = num_classes
        self.ignore_label = ignore_label
        self.empty_label = empty_label
        self._size = num_classes + 1  # rows/columns 0..num_classes; row and column 0 stay unused
        self.fast = True  # CPU inputs take the compiled kernel (see update)
        self.reset()

    @property
    def semantic_labels(self) -> list[int]:
        """The labels scored by mIoU: 1..num_classes-1 (empty excluded)."""
        return list(range(1, self.num_classes))

    @property
    def confusion(self) -> Tensor:
        """A copy of the voxel confusion matrix [num_classes + 1, num_classes + 1], [gt, pred], int64."""
        return self._confusion.clone()

    @property
    def bev_confusion(self) -> Tensor:
        """A copy of the column confusion matrix [4, 4], [gt, pred]; codes 0 none, 1 vehicle, 2 road, 3 other."""
        return self._bev.clone()

    def reset(self) -> None:
        self._confusion = torch.zeros(self._size, self._size, dtype=torch.int64)
        self._bev = torch.zeros(4, 4, dtype=torch.int64)

    def merge(self, other: OccupancyMetric) -> OccupancyMetric:
        """Add the counts of ``other`` (for example another worker's) into this metric; returns self."""
        if (other.num_classes, other.ignore_label, other.empty_label) != (
            self.num_classes,
            self.ignore_label,
            self.empty_label,
        ):
            raise ValueError(
                "OccupancyMetric.merge needs metrics with the same num_classes, ignore_label and empty_label"
            )
        self._confusion += other._confusion
        self._bev += other._bev
        return self

    def state_dict(self) -> dict[str, Any]:
        """The accumulated counts as plain lists (JSON-able), so another process can merge them."""
        return {
            "num_classes": self.num_classes,
            "ignore_label": self.ignore_label,
            "empty_label": self.empty_label,
            "confusion": self._confusion.tolist(),
            "bev_confusion": self._bev.tolist(),
        }

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> OccupancyMetric:
        """The inverse of ``state_dict``."""
        metric = cls(
            num_classes=state["num_classes"],
            ignore_label=state["ignore_label"],
            empty_label=state.get("empty_label", state["num_classes"]),
        )
        confusion = torch.tensor(state["confusion"], dtype=torch.int64)
        bev = torch.tensor(state["bev_confusion"], dtype=torch.int64)
        if confusion.shape != metric._confusion.shape or bev.shape != metric._bev.shape:
            raise ValueError("OccupancyMetric.from_state: the confusion matrices have the wrong shape")
        metric._confusion, metric._bev = confusion, bev
        return metric

    def update(self, pred_labels: Tensor, gt_labels: Tensor) -> None:
        """Add one frame (or a batch): pred_labels, gt_labels [..., X, Y, Z] integer labels.

        CPU tensors go through a compiled one-pass kernel (vogs_cp_core._metrics_numba); others, or
        any tensor with ``fast=False`` set on the instance, through the torch ops below. Both give the
        same counts and the same errors.
        """
        self._check_types(pred_labels, gt_labels)
        if self.fast and pred_labels.device.type == "cpu" and gt_labels.device.type == "cpu":
            self._update_numba(pred_labels, gt_labels)
            return
        pred, gt = self._check(pred_labels, gt_labels)
        valid = gt != self.ignore_label  # [..., X, Y, Z]
        pairs = gt[valid] * self._size + pred[valid]
        counts = torch.bincount(pairs, minlength=self._size * self._size)
        self._confusion += counts.reshape(self._size, self._size).cpu()

        gt_cols = self._bev_codes(gt, valid)  # [..., X, Y]
        pred_cols = self._bev_codes(pred, valid)
        counted = valid.any(dim=-1)  # [..., X, Y]
        bev_pairs = gt_cols[counted] * 4 + pred_cols[counted]
        self._bev += torch.bincount(bev_pairs, minlength=16).reshape(4, 4).cpu()

    def compute(self) -> dict[str, Any]:
        """Scores in percent over everything seen since the last reset.

        Returns {"iou": geometric IoU or None, "precision", "recall": of occupied vs empty (or None),
        "miou": mean over present classes or None,
        "per_class": {label: IoU or None} for labels 1..num_classes-1, "bev": {"vehicle", "road",
        "other": IoU or None}, "absent": [labels absent from GT and prediction]}.
        """
        # numpy on the [gt, pred] counts (per-element torch reads took ~30 us each: 3 scores a frame)
        cm = self._confusion.double().numpy()
        per_class: dict[int, float | None] = {}
        absent: list[int] = []
        class_iou = _ious_from_counts(cm)
        for label in self.semantic_labels:
            iou = class_iou[label]
            per_class[label] = iou
            if iou is None:
                absent.append(label)
        present = [v for v in per_class.values() if v is not None]
        miou = sum(present) / len(present) if present else None

        occupied = slice(1, self.num_classes)  # labels 1..num_classes-1
        tp = float(cm[occupied, occupied].sum())
        fp = float(cm[self.empty_label, occupied].sum())
        fn = float(cm[occupied, self.empty_label].sum())
        iou = _ratio(tp, tp + fp + fn)

        bev_iou = _ious_from_counts(self._bev.double().numpy())
        bev_scores = {name: bev_iou[code] for code, name in enumerate(BEV_CLASSES, start=1)}
        return {"iou": iou, "precision": _ratio(tp, tp + fp), "recall": _ratio(tp, tp + fn), "miou": miou,
                "per_class": per_class, "bev": bev_scores, "absent": absent}

    def _update_numba(self, pred_labels: Tensor, gt_labels: Tensor) -> None:
        from vogs_cp_core._metrics_numba import confusion_update

        nz = gt_labels.shape[-1]
        pred = pred_labels.detach().contiguous().numpy().reshape(-1, nz)
        gt = gt_labels.detach().contiguous().numpy().reshape(-1, nz)
        confusion, bev = self._confusion.numpy(), self._bev.numpy()  # updated in place, all or nothing
        bad, _, _ = confusion_update(pred, gt, self.ignore_label, self.num_classes, VEHICLE_LABEL, ROAD_LABEL,
                                         confusion, bev)
        if bad:
            self._check(pred_labels, gt_labels)  # raises the torch path's error (GT checked first)
            raise AssertionError("the compiled metric found a bad label that the torch check did not")

    def _check_types(self, pred_labels: Tensor, gt_labels: Tensor) -> None:
        for name, value in (("pred_labels", pred_labels), ("gt_labels", gt_labels)):
            if not isinstance(value, Tensor):
                raise TypeError(
                    f"OccupancyMetric.update {name} must be a torch.Tensor, got {type(value).__name__}"
                )
            if value.dtype.is_floating_point or value.dtype.is_complex or value.dtype == torch.bool:
                raise TypeError(f"OccupancyMetric.update {name} must hold integer labels, got {value.dtype}")
            if value.dim() < 3:
                raise ValueError(
                    f"OccupancyMetric.update {name} must be [X, Y, Z] or [B, X, Y, Z], got {list(value.shape)}"
                )
        if pred_labels.shape != gt_labels.shape:
            raise ValueError(
                f"OccupancyMetric.update pred_labels {list(pred_labels.shape)} and gt_labels "
                f"{list(gt_labels.shape)} differ in shape"
            )

    def _check(self, pred_labels: Tensor, gt_labels: Tensor) -> tuple[Tensor, Tensor]:
        pred, gt = pred_labels.long(), gt_labels.long()
        gt_bad = (gt != self.ignore_label) & ((gt < 1) | (gt > self.num_classes))
        if gt_bad.any():
            raise ValueError(
                f"OccupancyMetric.update gt_labels holds {gt[gt_bad][0].item()}, outside "
                f"{{{self.ignore_label}}} and 1..{self.num_classes}"
            )
        pred_bad = ((pred < 1) | (pred > self.num_classes)) & (gt != self.ignore_label)
        if pred_bad.any():
            raise ValueError(
                f"OccupancyMetric.update pred_labels holds {pred[pred_bad][0].item()} inside the mask, "
                f"outside 1..{self.num_classes}"
            )
        return pred, gt

    def _bev_codes(self, labels: Tensor, valid: Tensor) -> Tensor:
        """labels, valid [..., X, Y, Z] -> BEV codes [..., X, Y] from the valid voxels of each column."""
        occupied = valid & (labels >= 1) & (labels < self.empty_label)
        vehicle = (valid & (labels == VEHICLE_LABEL)).any(dim=-1)
        road = (valid & (labels == ROAD_LABEL)).any(dim=-1)
        other = occupied.any(dim=-1)
        codes = torch.zeros(labels.shape[:-1], dtype=torch.long, device=labels.device)
        codes[other] = 3
        codes[road] = 2
        codes[vehicle] = 1
        return codes


def _ious_from_counts(cm: np.ndarray) -> list[float | None]:
    """IoU in percent of every class k from a [gt, pred] confusion matrix (float64); None where k is in neither."""
    diag, gt, pred = np.diag(cm), cm.sum(axis=1), cm.sum(axis=0)
    out = []
    for k in range(len(cm)):
        tp = float(diag[k])
        fn, fp = float(gt[k]) - tp, float(pred[k]) - tp
        out.append(_ratio(tp, tp + fp + fn))
    return out


def _ratio(tp: float, union: float) -> float | None:
    return None if union == 0 else 100.0 * tp / union
