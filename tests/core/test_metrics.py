"""OccupancyMetric on hand-computed confusion cases over two frames, absent classes, the mask, BEV."""

from __future__ import annotations

import json

import pytest
import torch

from vogs_cp_core.metrics import OccupancyMetric

# Two frames of a [1, 4, 2] grid: 4 columns (y) of 2 voxels (z). 0 is unknown, 13 empty.
GT_A = [[[8, 13], [5, 13], [1, 0], [0, 0]]]
PRED_A = [[[8, 13], [8, 5], [1, 13], [3, 3]]]
GT_B = [[[3, 13], [13, 13], [8, 8], [5, 0]]]
PRED_B = [[[13, 13], [7, 13], [8, 1], [5, 8]]]


def _t(rows, dtype=torch.uint8) -> torch.Tensor:
    return torch.tensor(rows, dtype=dtype)


def _two_frame_metric() -> OccupancyMetric:
    metric = OccupancyMetric()
    metric.update(_t(PRED_A), _t(GT_A))
    metric.update(_t(PRED_B), _t(GT_B))
    return metric


def test_two_frames_hand_computed_per_class_and_miou():
    scores = _two_frame_metric().compute()
    # Inside GT != 0 over both frames, [gt -> pred]:
    # class 1: TP (A, y2 z0), FP (B, y2 z1: 8 -> 1)                    -> 1 / 2
    # class 3: FN (B, y0 z0: 3 -> 13); A's predicted 3s lie in unknown  -> 0 / 1
    # class 5: FN (A: 5 -> 8), FP (A: 13 -> 5), TP (B, y3 z0)            -> 1 / 3
    # class 7: FP (B: 13 -> 7)                                           -> 0 / 1
    # class 8: TP (A y0), FP (A: 5 -> 8), TP (B y2 z0), FN (B: 8 -> 1)   -> 2 / 4
    per_class = scores["per_class"]
    assert per_class[1] == pytest.approx(50.0)
    assert per_class[3] == pytest.approx(0.0)
    assert per_class[5] == pytest.approx(100.0 / 3)
    assert per_class[7] == pytest.approx(0.0)
    assert per_class[8] == pytest.approx(50.0)
    assert scores["absent"] == [2, 4, 6, 9, 10, 11, 12]
    assert all(per_class[label] is None for label in scores["absent"])
    assert sorted(per_class) == list(range(1, 13))
    assert scores["miou"] == pytest.approx((50.0 + 0.0 + 100.0 / 3 + 0.0 + 50.0) / 5)


def test_two_frames_hand_computed_geometric_iou():
    # occupied (1..12) vs empty (13): TP 3 + 3, FP (A 13 -> 5, B 13 -> 7) 2, FN (B 3 -> 13) 1
    scores = _two_frame_metric().compute()
    assert scores["iou"] == pytest.approx(100.0 * 6 / 9)
    assert scores["precision"] == pytest.approx(100.0 * 6 / 8) and scores["recall"] == pytest.approx(100.0 * 6 / 7)


def test_two_frames_hand_computed_bev():
    # Columns with a known voxel, built from their known voxels only, gt -> pred:
    # A: y0 vehicle -> vehicle, y1 road -> vehicle, y2 other -> other, y3 not counted (all unknown)
    # B: y0 other -> none, y1 none -> other, y2 vehicle -> vehicle, y3 road -> road (pred's 8 is in unknown)
    bev = _two_frame_metric().compute()["bev"]
    assert bev["vehicle"] == pytest.approx(100.0 * 2 / 3)
    assert bev["road"] == pytest.approx(50.0)
    assert bev["other"] == pytest.approx(100.0 / 3)


def test_bev_rule_vehicle_over_road_over_other():
    metric = OccupancyMetric()
    gt = _t([[[1, 5, 8], [1, 5, 13], [2, 1, 13], [13, 13, 13]]])
    metric.update(gt, gt)
    codes = metric.bev_confusion.diagonal().tolist()  # none, vehicle, road, other
    assert codes == [1, 1, 1, 1]
    # a column whose GT is vehicle but whose prediction has road and no vehicle
    metric = OccupancyMetric()
    metric.update(_t([[[5, 1, 13]]]), _t([[[1, 5, 8]]]))
    bev = metric.compute()["bev"]
    assert bev == {"vehicle": 0.0, "road": 0.0, "other": None}


def test_batched_update_equals_frame_by_frame_and_dtypes_agree():
    batched = OccupancyMetric()
    batched.update(torch.stack((_t(PRED_A), _t(PRED_B))).long(), torch.stack((_t(GT_A), _t(GT_B))).long())
    assert torch.equal(batched.confusion, _two_frame_metric().confusion)
    assert torch.equal(batched.bev_confusion, _two_frame_metric().bev_confusion)
    assert batched.compute() == _two_frame_metric().compute()


def test_accumulates_counts_not_per_frame_averages():
    # frame A alone and frame B alone give class-8 IoUs of 1/2 and 1/2, but class 5 gives 0/2 and 1/1:
    # the per-frame average would be 50, the accumulated value is 1/3.
    a, b = OccupancyMetric(), OccupancyMetric()
    a.update(_t(PRED_A), _t(GT_A))
    b.update(_t(PRED_B), _t(GT_B))
    assert a.compute()["per_class"][5] == 0.0 and b.compute()["per_class"][5] == 100.0
    assert _two_frame_metric().compute()["per_class"][5] == pytest.approx(100.0 / 3)


def test_merge_equals_one_metric_over_both_frames_and_reset_clears():
    a, b = OccupancyMetric(), OccupancyMetric()
    a.update(_t(PRED_A), _t(GT_A))
    b.update(_t(PRED_B), _t(GT_B))
    assert a.merge(b) is a
    assert a.compute() == _two_frame_metric().compute()
    a.reset()
    empty = a.compute()
    assert empty["iou"] is None and empty["miou"] is None
    assert empty["absent"] == list(range(1, 13))
    assert empty["bev"] == {"vehicle": None, "road": None, "other": None}
    with pytest.raises(ValueError, match="same num_classes"):
        a.merge(OccupancyMetric(num_classes=5, empty_label=5))


def test_absent_classes_are_never_scored_one():
    # a perfect prediction of a scene with only vehicles and empty space
    gt = _t([[[8, 13], [13, 13]]])
    metric = OccupancyMetric()
    metric.update(gt.clone(), gt)
    scores = metric.compute()
    assert scores["per_class"][8] == 100.0
    assert scores["absent"] == [c for c in range(1, 13) if c != 8]
    assert scores["miou"] == 100.0 and scores["iou"] == 100.0
    # a class predicted but not in GT is present: it scores 0 and pulls mIoU down
    metric.update(_t([[[8, 13], [13, 2]]]), gt)
    scores = metric.compute()
    assert scores["per_class"][2] == 0.0
    assert 2 not in scores["absent"]
    assert scores["miou"] == pytest.approx(50.0)


def test_unknown_voxels_are_ignored_whatever_is_predicted_there():
    gen = torch.Generator().manual_seed(0)
    gt = torch.randint(0, 14, (2, 6, 5, 4), generator=gen)
    pred = torch.randint(1, 14, (2, 6, 5, 4), generator=gen)
    other = torch.where(gt == 0, torch.randint(1, 14, gt.shape, generator=gen), pred)
    m1, m2 = OccupancyMetric(), OccupancyMetric()
    m1.update(pred, gt)
    m2.update(other, gt)
    assert torch.equal(m1.confusion, m2.confusion)
    assert torch.equal(m1.bev_confusion, m2.bev_confusion)
    assert m1.confusion.sum().item() == (gt != 0).sum().item()
    assert m1.confusion[0].sum().item() == 0


def test_random_case_matches_a_brute_force_count():
    gen = torch.Generator().manual_seed(1)
    gt = torch.randint(0, 14, (3, 5, 4, 3), generator=gen)
    pred = torch.randint(1, 14, (3, 5, 4, 3), generator=gen)
    metric = OccupancyMetric()
    metric.update(pred, gt)
    scores = metric.compute()
    valid = gt != 0
    for c in range(1, 13):
        tp = ((gt == c) & (pred == c) & valid).sum().item()
        union = (((gt == c) | (pred == c)) & valid).sum().item()
        expected = None if union == 0 else 100.0 * tp / union
        assert scores["per_class"][c] == pytest.approx(expected)


@pytest.mark.parametrize(
    ("pred", "gt", "error", "message"),
    [
        (
            torch.ones(2, 2, 2),
            torch.ones(2, 2, 2, dtype=torch.long),
            TypeError,
            "pred_labels must hold integer",
        ),
        (
            torch.ones(2, 2, 2, dtype=torch.long),
            torch.ones(2, 2, 3, dtype=torch.long),
            ValueError,
            "differ in shape",
        ),
        (torch.ones(2, 2, dtype=torch.long), torch.ones(2, 2, dtype=torch.long), ValueError, r"\[X, Y, Z\]"),
        (
            torch.zeros(1, 1, 2, dtype=torch.long),
            torch.ones(1, 1, 2, dtype=torch.long),
            ValueError,
            "pred_labels holds 0",
        ),
        (torch.ones(1, 1, 2, dtype=torch.long), torch.full((1, 1, 2), 14), ValueError, "gt_labels holds 14"),
    ],
)
@pytest.mark.parametrize("fast", [True, False], ids=["compiled", "torch"])
def test_bad_inputs_are_named(pred, gt, error, message, fast):
    metric = OccupancyMetric()
    metric.fast = fast
    with pytest.raises(error, match=message):
        metric.update(pred, gt)
    assert int(metric.confusion.sum()) == 0 and int(metric.bev_confusion.sum()) == 0  # nothing half-added


@pytest.mark.parametrize("dtype", [torch.uint8, torch.int32, torch.int64])
def test_compiled_and_torch_updates_count_the_same(dtype):
    gen = torch.Generator().manual_seed(4)
    fast, slow = OccupancyMetric(), OccupancyMetric()
    slow.fast = False
    for shape in ((20, 18, 16), (2, 9, 7, 5)):
        gt = torch.randint(0, 14, shape, generator=gen)
        gt[..., :3][gt[..., :3] > 6] = 8  # vehicles low in some columns: BEV precedence matters
        pred = torch.randint(1, 14, shape, generator=gen)
        pred[gt == 0] = 0  # outside the mask anything goes, even 0
        for metric in (fast, slow):
            metric.update(pred.to(dtype), gt.to(dtype))
    assert torch.equal(fast.confusion, slow.confusion)
    assert torch.equal(fast.bev_confusion, slow.bev_confusion)
    assert int(fast.bev_confusion.sum()) > 0


def test_compiled_update_reports_the_gt_error_first_like_torch():
    pred = torch.ones(1, 1, 4, dtype=torch.long)
    gt = torch.ones(1, 1, 4, dtype=torch.long)
    pred[0, 0, 0] = 0  # a bad prediction early in flat order ...
    gt[0, 0, 3] = 20  # ... and a bad GT later: the GT is named, as the torch path does
    with pytest.raises(ValueError, match="gt_labels holds 20"):
        OccupancyMetric().update(pred, gt)


def test_state_dict_round_trips_through_json():
    state = json.loads(json.dumps(_two_frame_metric().state_dict()))
    restored = OccupancyMetric.from_state(state)
    assert restored.compute() == _two_frame_metric().compute()
    state["confusion"] = state["confusion"][:-1]
    with pytest.raises(ValueError, match="wrong shape"):
        OccupancyMetric.from_state(state)
