"""Checkpoints (round trip with weights_only), loaders, the learning-rate schedule and the training step."""

from __future__ import annotations

import pytest
import torch

from vogs_cp.agents import training
from vogs_cp.agents.training import (
    CHECKPOINT_FORMAT,
    CheckpointError,
    MissingCheckpointError,
    TrainConfig,
    Trainer,
    encoder_from_checkpoint,
    fusion_from_checkpoint,
    load_checkpoint,
    load_encoder,
    load_fusion,
    lr_factor,
    save_checkpoint,
)
from vogs_cp_core.encoder import EncoderConfig, GaussianEncoder
from vogs_cp_core.fusion import CrossAgentFusion

SMALL = EncoderConfig(num_gaussians=32, embed_dim=16, num_blocks=1, feature_dim=8,
                      backbone_channels=(8, 8, 8, 8), image_size=(32, 24))


def _checkpoint() -> dict:
    torch.manual_seed(0)
    enc = GaussianEncoder(SMALL)
    with torch.no_grad():
        enc.empty_weight.fill_(7.5)
    fusion = CrossAgentFusion(pooling="mean", hidden=16)
    return {
        "format": CHECKPOINT_FORMAT,
        "encoder_config": SMALL.to_dict(),
        "encoder": enc.state_dict(),
        "fusion_config": fusion.config(),
        "fusion": fusion.state_dict(),
        "splat": {"radius_sigmas": 3.0},
        "history": {"single": {"config": {"lr": 1e-3}, "metrics": {"loss_last50": 1.5}}},
    }


def test_checkpoint_round_trip_with_weights_only(tmp_path) -> None:
    ckpt = _checkpoint()
    path = tmp_path / "model.pt"
    save_checkpoint(path, ckpt)
    raw = torch.load(path, weights_only=True)  # plain tensors and JSON-able values only
    assert raw["history"]["single"]["metrics"]["loss_last50"] == 1.5
    enc = load_encoder(path)
    assert not enc.training and float(enc.empty_weight) == 7.5
    for name, value in ckpt["encoder"].items():
        assert torch.equal(enc.state_dict()[name], value), name
    fusion = load_fusion(path)
    assert fusion.pooling == "mean" and fusion.mlp[0].out_features == 16
    images, l2i = torch.rand(1, 4, 3, 24, 32), torch.eye(4).repeat(1, 4, 1, 1)
    original = GaussianEncoder(SMALL)
    original.load_state_dict(ckpt["encoder"])
    a, b = original.eval()(images, l2i)[0], enc(images, l2i)[0]
    assert all(torch.equal(x, y) for x, y in zip(a.as_tuple(), b.as_tuple()))


def test_missing_and_foreign_checkpoints_are_typed_errors(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(training, "WEIGHTS_DIR", tmp_path / "none")
    assert training.shipped_checkpoint() is None
    with pytest.raises(MissingCheckpointError, match="no checkpoint shipped"):
        load_encoder()
    with pytest.raises(FileNotFoundError):  # the agents catch this to explain --encoder learned
        load_fusion(tmp_path / "absent.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="bad.pt: not a readable vogs-cp checkpoint"):
        load_checkpoint(bad)
    other = tmp_path / "other.pt"
    torch.save({"format": 99, "encoder": {}}, other)
    with pytest.raises(CheckpointError, match="not a vogs-cp checkpoint of format 1"):
        load_checkpoint(other)
    ckpt = _checkpoint()
    del ckpt["fusion"]
    with pytest.raises(CheckpointError, match="no learned fusion"):
        fusion_from_checkpoint(ckpt)
    with pytest.raises(CheckpointError, match="no 'naive_encoder'"):
        encoder_from_checkpoint(ckpt, variant="naive")


def test_shipped_checkpoint_loads_when_present() -> None:
    path = training.shipped_checkpoint()
    if path is None:
        pytest.skip("no checkpoint shipped in this build")
    assert path.stat().st_size <= 10 * 1024 * 1024
    ckpt = load_checkpoint(path)
    enc = encoder_from_checkpoint(ckpt)
    assert enc.cfg.num_gaussians in (6400, 25600) and "fusion" in ckpt
    fusion_from_checkpoint(ckpt)


def test_lr_schedule_warms_up_then_decays_to_zero() -> None:
    assert lr_factor(0, warmup=10, total=110) == pytest.approx(0.1)
    assert lr_factor(9, warmup=10, total=110) == pytest.approx(1.0)
    assert lr_factor(10, warmup=10, total=110) == pytest.approx(1.0)
    assert lr_factor(60, warmup=10, total=110) == pytest.approx(0.5)
    assert lr_factor(110, warmup=10, total=110) == pytest.approx(0.0)


def test_trainer_clips_accumulates_and_resumes() -> None:
    cfg = TrainConfig(stage="single", data="", out="", steps=20, lr=0.1, warmup=2, clip=1.0, accum=2)
    w = torch.nn.Parameter(torch.tensor([3.0, 4.0]))
    trainer = Trainer([w], cfg)
    loss, norm = trainer.update(iter([(w * 100).sum() / 2, (w * 100).sum() / 2]))
    assert loss == pytest.approx(700.0)
    assert norm == pytest.approx(100 * 2**0.5)  # the norm before clipping, of the accumulated gradient
    assert trainer.step == 1
    state = trainer.state()
    again = Trainer([torch.nn.Parameter(w.detach().clone())], cfg)
    again.load_state(state)
    assert again.step == 1 and again.sched.get_last_lr() == trainer.sched.get_last_lr()
