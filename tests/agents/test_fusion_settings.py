"""--fusion-radius and --pooling (TrainConfig.fusion_radius, .pooling): the learned-fusion stage builds its
module with them over the --init checkpoint's weights, without them keeps the checkpoint's settings, and
any other stage refuses them naming the flag."""

from __future__ import annotations

import pytest
import torch

from vogs_cp.agents.cli import train as train_cli
from vogs_cp.agents.tools import training
from vogs_cp.agents.tools.train_config import POOLINGS, TrainConfig
from vogs_cp.errors import VogsCpError
from vogs_cp_core import VoxelGrid
from vogs_cp_core.encoder import EncoderConfig, GaussianEncoder
from vogs_cp_core.fusion import CrossAgentFusion

TINY = EncoderConfig(num_gaussians=16, embed_dim=16, num_blocks=1, feature_dim=8, backbone_channels=(8, 8, 8, 8),
                     image_size=(32, 24))


def _base() -> dict:
    torch.manual_seed(0)
    fusion = CrossAgentFusion(hidden=16)
    return {"encoder_config": TINY.to_dict(), "encoder": GaussianEncoder(TINY).state_dict(),
            "fusion_config": fusion.config(), "fusion": fusion.state_dict(), "splat": {"radius_sigmas": 3.0}}


@pytest.mark.parametrize(("flags", "radius", "pooling"), [
    ({}, 0.4, "attention"),
    ({"fusion_radius": 0.8}, 0.8, "attention"),
    ({"pooling": "mean"}, 0.4, "mean"),
    ({"fusion_radius": 0.8, "pooling": "mean"}, 0.8, "mean"),
])
def test_the_learned_stage_takes_the_flags_over_the_checkpoints_weights(monkeypatch, flags, radius, pooling):
    base = _base()
    monkeypatch.setattr(training, "_training_frames", lambda *a, **k: [])
    cfg = TrainConfig(stage="collab", data="unused", out="unused", init="base.pt", **flags)
    stage, ckpt, _ = training._collab_stage(cfg, base=base, grid=VoxelGrid(), device=torch.device("cpu"))
    fusion = stage.module
    assert (fusion.radius, fusion.pooling) == (radius, pooling)
    assert fusion.config()["hidden"] == 16  # the rest of the checkpoint's settings
    assert all(torch.equal(fusion.state_dict()[k], v) for k, v in base["fusion"].items())


def test_the_flags_are_generated_from_the_config_and_refused_elsewhere():
    import argparse

    parser = argparse.ArgumentParser()
    train_cli.add_arguments(parser)
    args = parser.parse_args(["--stage", "collab", "--data", "d", "--out", "o", "--init", "i",
                              "--fusion-radius", "0.8", "--pooling", "mean"])
    cfg = train_cli.config_from_args(args)
    assert (cfg.fusion_radius, cfg.pooling) == (0.8, "mean")
    defaults = train_cli.config_from_args(parser.parse_args(["--stage", "collab", "--data", "d", "--out", "o"]))
    assert (defaults.fusion_radius, defaults.pooling) == (None, None) and POOLINGS == ("attention", "mean")
    with pytest.raises(SystemExit):
        parser.parse_args(["--stage", "collab", "--data", "d", "--out", "o", "--pooling", "max"])
    for cfg, message in [
        (TrainConfig(stage="single", data="d", out="o", pooling="mean"), "--pooling: settings of the learned fusion"),
        (TrainConfig(stage="collab", fusion="naive", data="d", out="o", fusion_radius=0.8), "--fusion-radius: "),
        (TrainConfig(stage="collab", data="d", out="o", fusion_radius=0.0), "--fusion-radius must be > 0"),
    ]:
        with pytest.raises(VogsCpError, match=message):
            training.train(cfg)
