"""The shipped checkpoint's scores, pinned: a short `vogs-cp eval` of it, so a weaker checkpoint fails.

docs/results/table1/eval-test.md is the published evaluation: 24 ego frames of the 4 synthetic test towns of
seed 29 (`vogs-cp generate --out data/synth --seed 29 --cavs 3 --frames 6 --frame-step 10
--scenarios-per-split train=0,validate=0,test=4 --image-size 384x288`, docs/results/table1/README.md), too
long for a test. This one evaluates the first 2 of them: town_s29_test_00 generated with 2 frames instead
of 6 writes the same camera, LiDAR and YAML files for them (only its data_protocol.yaml differs), and
``evaluate_split`` scores them as `vogs-cp eval --data DIR --split test` does.
"""

from __future__ import annotations

import pytest

# IoU and mIoU (percent) of each column on those 2 frames: `vogs-cp eval` of the shipped checkpoint
# (agents/weights/vogs_cp.pt, 1 block, 4,800 anchors, its encoder and fusion trained together, also on budget-cut
# sets; sha256 2c06c3b5...), 2026-12-24 on the 2-core AMD EPYC (AVX2). The published 24 frames give 52.82 / 23.56
# single and 65.93 / 32.57 learned.
PINNED = {
    "single": (51.31, 21.33),
    "zero-shot": (33.87, 18.57),
    "naive": (60.56, 22.28),
    "learned": (63.79, 25.97),
    "single (ego GT)": (67.89, 26.12),
}
# Percentage points either way: room for another CPU's float rounding (a voxel or two of a rare class), not for
# another checkpoint. On these frames the checkpoint shipped before (a6921348, `git show
# 89f93bd:agents/weights/vogs_cp.pt`, the joint stage without the cut) scores 37.21 IoU zero-shot, f704654 (`git show
# f704654:agents/weights/vogs_cp.pt`, its fusion absorbing the matched received Gaussians over the frozen encoder)
# 62.01 / 24.10 learned, `--ckpt large` 48.22 / 58.08 IoU single / learned: all three fail.
TOLERANCE = 1.0


@pytest.fixture(scope="module")
def first_test_frames(tmp_path_factory):
    from vogs_cp.scenarios import generate_town

    root = tmp_path_factory.mktemp("table1")
    generate_town(root, seed=29, n_cavs=3, n_frames=2, frame_step=10, splits={"test": 1}, image_size=(384, 288),
                  progress=False, workers=1)
    return root


def test_the_shipped_checkpoint_scores_what_it_scored_on_the_first_test_frames(first_test_frames,
                                                                                shipped_checkpoint_path):
    from vogs_cp.agents.tools.evaluate import evaluate_split

    _, payload = evaluate_split(first_test_frames, split="test", ckpt_path=None, device="cpu")
    assert payload["frames"] == 2
    scores = {name: (round(r["iou"], 2), round(r["miou"], 2)) for name, r in payload["results"].items()}
    assert set(scores) == set(PINNED)
    for name, (iou, miou) in PINNED.items():
        assert scores[name] == pytest.approx((iou, miou), abs=TOLERANCE), (name, scores)
