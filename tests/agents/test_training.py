"""Checkpoints (round trip with weights_only), loaders, the learning-rate schedule and the training step."""

from __future__ import annotations

import pytest
import torch

from vogs_cp.agents import checkpoints
from vogs_cp.agents.checkpoints import (
    CHECKPOINT_FORMAT,
    CheckpointError,
    MissingCheckpointError,
    encoder_from_checkpoint,
    fusion_from_checkpoint,
    load_checkpoint,
    load_encoder,
    load_fusion,
    read_checkpoint,
    save_checkpoint,
)
from vogs_cp.agents.tools.training import TrainConfig, Trainer, lr_factor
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
    assert not enc.training and float(enc.empty_weight.detach()) == 7.5
    for name, value in ckpt["encoder"].items():
        assert torch.equal(enc.state_dict()[name], value), name
    fusion = load_fusion(path)
    assert fusion.pooling == "mean" and fusion.mlp[0].out_features == 16
    images, l2i = torch.rand(1, 4, 3, 24, 32), torch.eye(4).repeat(1, 4, 1, 1)
    original = GaussianEncoder(SMALL)
    original.load_state_dict(ckpt["encoder"])
    a, b = original.eval()(images, l2i)[0], enc(images, l2i)[0]
    assert all(torch.equal(x, y) for x, y in zip(a.as_tuple(), b.as_tuple()))


def test_a_vehicle_reads_its_checkpoint_once_until_the_file_changes(tmp_path, monkeypatch) -> None:
    """read_checkpoint (model choice, encoder and fusion of one vehicle) reads a file once, again after
    it was rewritten, and never caches a failure."""
    path = tmp_path / "model.pt"
    save_checkpoint(path, _checkpoint())
    reads = []
    real = checkpoints.load_checkpoint
    monkeypatch.setattr(checkpoints, "load_checkpoint", lambda p=None: reads.append(p) or real(p))
    first = read_checkpoint(path)
    assert read_checkpoint(str(path)) is first and len(reads) == 1
    ckpt = _checkpoint()
    ckpt["splat"] = {"radius_sigmas": 2.5}
    ckpt["history"]["collab-learned"] = {"config": {"lr": 1e-4}, "metrics": {}}
    save_checkpoint(path, ckpt)  # another size (and mtime): read again
    assert read_checkpoint(path)["splat"]["radius_sigmas"] == 2.5 and len(reads) == 2
    path.write_bytes(b"not a checkpoint")
    for _ in range(2):
        with pytest.raises(CheckpointError, match="not a readable"):
            read_checkpoint(path)
    assert len(reads) == 4
    with pytest.raises(MissingCheckpointError):
        read_checkpoint(tmp_path / "absent.pt")


def test_missing_and_foreign_checkpoints_are_typed_errors(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(checkpoints, "WEIGHTS_DIR", tmp_path / "none")
    assert checkpoints.shipped_checkpoint() is None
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


def test_the_shipped_checkpoint_loads(shipped_checkpoint_path) -> None:
    path = shipped_checkpoint_path
    assert path.stat().st_size <= 10 * 1024 * 1024
    ckpt = load_checkpoint(path)
    enc = encoder_from_checkpoint(ckpt)
    assert enc.anchor_feat.shape[0] == enc.cfg.num_gaussians and 0 < enc.cfg.num_gaussians <= 25600
    if "fusion" in ckpt:
        assert isinstance(fusion_from_checkpoint(ckpt), CrossAgentFusion)


def test_a_given_checkpoint_decides_auto_and_is_never_replaced_by_a_fallback(tmp_path) -> None:
    from vogs_cp.agents.checkpoints import choose_models

    path = tmp_path / "mine.pt"
    save_checkpoint(path, _checkpoint())
    choice = choose_models("auto", "auto", str(path))
    assert (choice.encoder, choice.fusion, choice.anchors) == ("learned", "learned", 32)
    assert choice.checkpoint == str(path.resolve()) and choice.checkpoint_name() == f"checkpoint {path.resolve()}"
    no_fusion = _checkpoint()
    del no_fusion["fusion"], no_fusion["fusion_config"]
    save_checkpoint(encoder_only := tmp_path / "encoder-only.pt", no_fusion)
    assert choose_models("auto", "auto", str(encoder_only)).fusion == "zero-shot"
    with pytest.raises(CheckpointError, match="encoder-only.pt: holds no fusion module"):
        choose_models("auto", "learned", str(encoder_only))
    with pytest.raises(CheckpointError, match="--ckpt: .*absent.pt: no such checkpoint file"):
        choose_models("auto", "auto", str(tmp_path / "absent.pt"))  # an error, not the oracle with a warning
    with pytest.raises(CheckpointError, match="--encoder oracle and --fusion zero-shot use no checkpoint"):
        choose_models("oracle", "zero-shot", str(path))
    assert choose_models("oracle", "zero-shot").checkpoint is None


def test_ckpt_takes_the_name_of_a_checkpoint_shipped_beside_the_default(tmp_path, monkeypatch) -> None:
    from vogs_cp.agents.checkpoints import checkpoint_path, choose_models

    monkeypatch.setattr(checkpoints, "WEIGHTS_DIR", tmp_path)
    save_checkpoint(tmp_path / "vogs_cp_tiny.pt", _checkpoint())
    assert checkpoints.shipped_names() == {"tiny": tmp_path / "vogs_cp_tiny.pt"}
    assert checkpoint_path("tiny") == tmp_path / "vogs_cp_tiny.pt"
    assert checkpoints.checkpoint_label("tiny") == "tiny (agents/weights/vogs_cp_tiny.pt)"
    assert checkpoints.checkpoint_label("runs/x.pt") == "runs/x.pt" and checkpoints.checkpoint_label(None) == "shipped"
    assert choose_models("auto", "auto", "tiny").checkpoint == str((tmp_path / "vogs_cp_tiny.pt").resolve())
    with pytest.raises(CheckpointError, match=r"huge: no such checkpoint file \(shipped by name: tiny\)"):
        load_checkpoint("huge")


def test_fallback_auto_is_fast_under_the_realtime_clock_with_the_default_checkpoint_alone(tmp_path) -> None:
    from vogs_cp.agents.checkpoints import choose_fallback, choose_models

    default = choose_models("auto", "auto")
    fast = str(checkpoints.shipped_names()["fast"].resolve())
    assert choose_fallback("auto", clock="realtime", models=default, checkpoint=None) == fast
    assert choose_fallback("auto", clock="virtual", models=default, checkpoint=None) is None  # no deadline there
    assert choose_fallback("none", clock="realtime", models=default, checkpoint=None) is None
    on_fast = choose_models("auto", "auto", "fast")
    assert choose_fallback("auto", clock="realtime", models=on_fast, checkpoint="fast") is None  # nothing lighter
    assert choose_fallback("fast", clock="realtime", models=on_fast, checkpoint="fast") is None  # itself: nothing to do
    oracle = choose_models("oracle", "zero-shot")
    assert choose_fallback("auto", clock="realtime", models=oracle, checkpoint=None) is None
    with pytest.raises(CheckpointError, match="--fallback fast: the run's encoder is oracle"):
        choose_fallback("fast", clock="realtime", models=oracle, checkpoint=None)
    save_checkpoint(small := tmp_path / "small.pt", _checkpoint())  # another image size than the default's
    w, h = SMALL.image_size
    with pytest.raises(CheckpointError, match=rf"--fallback {small}: its encoder takes {w}x{h} images, the run's 192x144"):
        choose_fallback(str(small), clock="realtime", models=default, checkpoint=None)
    with pytest.raises(CheckpointError, match="--fallback: .*absent.pt: no such checkpoint file"):
        choose_fallback(str(tmp_path / "absent.pt"), clock="realtime", models=default, checkpoint=None)


@pytest.mark.parametrize("name", sorted(checkpoints.shipped_names()))
def test_every_checkpoint_shipped_by_name_loads_its_models(name) -> None:
    ckpt = load_checkpoint(name)
    enc = encoder_from_checkpoint(ckpt)
    assert EncoderConfig.from_dict(ckpt["encoder_config"]) == enc.cfg
    assert isinstance(fusion_from_checkpoint(ckpt), CrossAgentFusion)
    assert checkpoints.shipped_names()[name].stat().st_size <= 10 * 1024 * 1024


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
    assert again.step == 1
    assert torch.equal(again.opt.state_dict()["state"][0]["exp_avg"], trainer.opt.state_dict()["state"][0]["exp_avg"])
    trainer.update(iter([w.sum()]), time_fraction=0.5)  # half the time budget spent: half-way down the cosine
    assert trainer.lr == pytest.approx(0.1 * lr_factor(10, warmup=2, total=20))


def test_train_resume_collab_and_eval_end_to_end(tmp_path) -> None:
    """Both stages, --resume and the evaluation table on a tiny generated town (a few steps, tiny model)."""
    import dataclasses
    import json

    from vogs_cp.agents.tools.evaluate import VARIANTS, evaluate
    from vogs_cp.agents.tools.training import load_samples, train
    from vogs_cp.cli import main as cli_main
    from vogs_cp.scenarios.synth.generate import generate_town
    from vogs_cp_core import VoxelGrid

    data = tmp_path / "ds"
    generate_town(data, seed=5, n_cavs=2, n_frames=1, splits={"train": 1, "test": 1}, image_size=(64, 48),
                  progress=False)
    overrides = {"embed_dim": 16, "num_blocks": 1, "feature_dim": 8, "backbone_channels": (8, 8, 8, 8)}
    single = TrainConfig(stage="single", data=str(data), out=str(tmp_path / "s.pt"), steps=2, warmup=1,
                         num_gaussians=64, image_size=(64, 48), encoder_overrides=overrides, checkpoint_every=1)
    train(single)
    assert load_checkpoint(tmp_path / "s.pt")["history"]["single"]["metrics"]["steps"] == 2
    train(dataclasses.replace(single, steps=3), resume=True)
    assert load_checkpoint(tmp_path / "s.pt")["history"]["single"]["metrics"]["steps"] == 3

    collab = dataclasses.replace(single, stage="collab", init=str(tmp_path / "s.pt"), out=str(tmp_path / "c.pt"),
                                 steps=1)
    train(collab)
    train(dataclasses.replace(collab, fusion="naive", init=str(tmp_path / "c.pt")))
    ckpt = load_checkpoint(tmp_path / "c.pt")
    assert {"encoder", "fusion", "naive_encoder"} <= set(ckpt)
    assert set(ckpt["history"]) == {"single", "collab-learned", "collab-naive"}

    # --init on the single stage fine-tunes that encoder; the base's own entry stays, its fusion does not
    tuned = dataclasses.replace(single, init=str(tmp_path / "c.pt"), out=str(tmp_path / "f.pt"), steps=1)
    train(tuned)
    fine = load_checkpoint(tmp_path / "f.pt")
    assert set(fine["history"]) == {"single", "single-finetune"} and "fusion" not in fine
    assert fine["history"]["single"]["metrics"]["steps"] == 3
    moved = [not torch.equal(fine["encoder"][k], ckpt["encoder"][k]) for k in ckpt["encoder"]]
    assert any(moved)  # one step from the base's weights, not from a fresh initialisation
    assert all(float((fine["encoder"][k].float() - v.float()).abs().max()) < 0.05 for k, v in ckpt["encoder"].items())

    samples = load_samples(data, split="test", image_size=(64, 48), grid=VoxelGrid(), egos="dataset")
    results = evaluate(ckpt, samples)
    assert set(results) == {*VARIANTS, "single (ego GT)"}
    # the single and zero-shot columns, recomputed here from the encoder and the splat alone
    from vogs_cp.agents.tools.training import encode, received_in_ego_frame
    from vogs_cp_core import Gaussians, OccupancyMetric, logits_to_labels, splat
    from vogs_cp_core.splatting import EmptyGaussian

    encoder = encoder_from_checkpoint(ckpt)
    empty = EmptyGaussian(weight=float(encoder.empty_weight.detach()))
    single, stacked, single_ego = OccupancyMetric(), OccupancyMetric(), OccupancyMetric()
    for s in samples:
        ego, *others = encode(encoder, [s.ego, *s.others], torch.device("cpu"))
        received = received_in_ego_frame(others, s.others, s.ego, VoxelGrid())
        labels = logits_to_labels(splat(ego, VoxelGrid(), empty=empty))
        single.update(labels, s.gt_collab)
        single_ego.update(labels, s.gt_ego)
        stacked.update(logits_to_labels(splat(Gaussians.cat([ego, *received]), VoxelGrid(), empty=empty)), s.gt_collab)
    assert results["single"] == single.compute() and results["single (ego GT)"] == single_ego.compute()
    assert results["zero-shot"] == stacked.compute()
    out = tmp_path / "table"
    assert cli_main(["eval", "--data", str(data), "--ckpt", str(tmp_path / "c.pt"), "--out", str(out)]) == 0
    assert "| mIoU |" in out.with_suffix(".md").read_text()
    assert json.loads(out.with_suffix(".json").read_text())["frames"] == len(samples)


def test_the_train_command_sets_the_encoder_size_and_the_runtime_builds_it(tmp_path) -> None:
    """--num-blocks, --embed-dim, --ffn-ratio and --depthwise-backbone reach the checkpoint's encoder
    config, and the vehicles' loader builds that architecture; with a checkpoint to start from they are
    refused, naming the flag."""
    from vogs_cp.cli import main as cli_main
    from vogs_cp.scenarios.synth.generate import generate_town

    data = tmp_path / "ds"
    generate_town(data, seed=5, n_cavs=2, n_frames=1, splits={"train": 1, "test": 1}, image_size=(64, 48),
                  progress=False)
    out = tmp_path / "small.pt"
    argv = ["train", "--stage", "single", "--data", str(data), "--out", str(out), "--steps", "1", "--warmup", "1",
            "--num-gaussians", "64", "--image-size", "64x48", "--num-blocks", "2", "--embed-dim", "16",
            "--ffn-ratio", "1", "--depthwise-backbone", "--device", "cpu"]
    assert cli_main(argv) == 0
    config = load_checkpoint(out)["encoder_config"]
    assert (config["num_blocks"], config["embed_dim"], config["ffn_ratio"], config["depthwise_backbone"]) == \
        (2, 16, 1, True)
    encoder = encoder_from_checkpoint(load_checkpoint(out))
    assert len(encoder.blocks) == 2 and encoder.blocks[0].ffn[0].out_features == 16
    assert any(m.groups > 1 for m in encoder.backbone.modules() if isinstance(m, torch.nn.Conv2d))
    refused = ["train", "--stage", "collab", "--data", str(data), "--out", str(tmp_path / "c.pt"), "--init",
               str(out), "--num-blocks", "2"]
    assert cli_main(refused) == 2
    # --init with fewer --num-blocks keeps the first blocks of the checkpoint's encoder, every other weight as it was
    shrunk = tmp_path / "one-block.pt"
    assert cli_main(["train", "--stage", "single", "--data", str(data), "--out", str(shrunk), "--init", str(out),
                     "--num-blocks", "1", "--steps", "1", "--warmup", "1", "--lr", "1e-12", "--device", "cpu"]) == 0
    one, two = encoder_from_checkpoint(load_checkpoint(shrunk)), encoder
    assert len(one.blocks) == 1 and load_checkpoint(shrunk)["encoder_config"]["embed_dim"] == 16
    torch.testing.assert_close(one.blocks[0].ffn[0].weight, two.blocks[0].ffn[0].weight, atol=1e-6, rtol=0)
    torch.testing.assert_close(one.anchor_feat, two.anchor_feat, atol=1e-6, rtol=0)
    for flags in (["--num-blocks", "3"], ["--embed-dim", "8"], ["--num-gaussians", "65"]):  # more than it has; another size
        assert cli_main(["train", "--stage", "single", "--data", str(data), "--out", str(tmp_path / "x.pt"), "--init",
                         str(out), *flags, "--steps", "1", "--device", "cpu"]) == 2
    assert cli_main(refused[:-2] + ["--num-gaussians", "40"]) == 2  # a collab stage's anchors are the checkpoint's


def test_fewer_num_gaussians_with_init_keeps_the_anchors_that_decide_the_most_labels(tmp_path) -> None:
    """--init with a smaller --num-gaussians keeps that many anchors of the checkpoint's encoder, in their
    order, those with the most label flips on the training split (label_flips against each frame's ego
    ground truth); every other weight as it was."""
    from vogs_cp.agents.tools.training import encode, load_samples
    from vogs_cp.cli import main as cli_main
    from vogs_cp.scenarios.synth.generate import generate_town
    from vogs_cp_core import VoxelGrid
    from vogs_cp_core.splatting import EmptyGaussian, label_flips

    data = tmp_path / "ds"
    generate_town(data, seed=5, n_cavs=2, n_frames=1, splits={"train": 1}, image_size=(64, 48), progress=False)
    base = tmp_path / "base.pt"
    assert cli_main(["train", "--stage", "single", "--data", str(data), "--out", str(base), "--steps", "3",
                     "--warmup", "1", "--num-gaussians", "64", "--image-size", "64x48", "--num-blocks", "1",
                     "--embed-dim", "16", "--device", "cpu"]) == 0
    ckpt = load_checkpoint(base)  # three steps leave every voxel to the empty Gaussian: weaken it
    ckpt["encoder"]["empty_weight"] = torch.tensor(0.02)
    save_checkpoint(base, ckpt)
    pruned = tmp_path / "pruned.pt"
    assert cli_main(["train", "--stage", "single", "--data", str(data), "--out", str(pruned), "--init", str(base),
                     "--num-gaussians", "40", "--steps", "1", "--warmup", "1", "--lr", "1e-12", "--device",
                     "cpu"]) == 0
    before, after = encoder_from_checkpoint(load_checkpoint(base)), encoder_from_checkpoint(load_checkpoint(pruned))
    assert load_checkpoint(pruned)["encoder_config"]["num_gaussians"] == 40 and after.anchor_feat.shape == (40, 16)
    # which anchor each kept row was: its feature row is the base's (lr 1e-12: one step moves nothing visible)
    dist = torch.cdist(after.anchor_feat.detach(), before.anchor_feat.detach())
    kept = dist.argmin(dim=1)
    assert float(dist.min(dim=1).values.max()) < 1e-4 and bool((kept[1:] > kept[:-1]).all())  # in order
    for name in ("anchor_means", "anchor_scales", "anchor_rots", "anchor_opacity", "anchor_semantics"):
        torch.testing.assert_close(getattr(after, name), getattr(before, name)[kept], atol=1e-6, rtol=0)
    torch.testing.assert_close(after.blocks[0].ffn[0].weight, before.blocks[0].ffn[0].weight, atol=1e-6, rtol=0)
    samples = load_samples(data, split="train", image_size=(64, 48), grid=VoxelGrid())
    empty = EmptyGaussian(weight=float(before.empty_weight.detach()))
    flips = sum(label_flips(encode(before, [s.ego], torch.device("cpu"))[0], VoxelGrid(), empty=empty, gt=s.gt_ego)
                for s in samples)
    dropped = torch.ones(64, dtype=torch.bool)
    dropped[kept] = False
    assert float(flips[kept].min()) >= float(flips[dropped].max()) and float(flips.sum()) > 0


@pytest.mark.parametrize("refine_unmatched,absorb_matched", [(True, True), (False, True), (True, False)])
def test_cached_fusion_frame_gives_the_logits_of_the_whole_fused_set(refine_unmatched, absorb_matched) -> None:
    """The learned stage's shortcut (fixed part splatted once, refined unmatched Gaussians through their
    support pairs) equals splatting fusion(ego, received), in value and in gradient."""
    from vogs_cp.agents.tools.training import cache_fusion_frame, fused_logits
    from vogs_cp_core import Gaussians, VoxelGrid, random_quaternions
    from vogs_cp_core.splatting import EmptyGaussian, splat

    grid = VoxelGrid((-3.0, -3.0, -1.2), (3.0, 3.0, 1.2), (15, 15, 6))
    gen = torch.Generator().manual_seed(3)

    def gaussians(n: int, shift: float) -> Gaussians:
        sem = torch.rand(n, 13, generator=gen) * 5
        sem[:, 12] = 0
        return Gaussians((torch.rand(n, 3, generator=gen) - 0.5) * 5 + shift, torch.rand(n, 3, generator=gen) * 0.4 + 0.1,
                         random_quaternions(n, generator=gen), torch.rand(n, generator=gen), sem)

    ego, received = gaussians(120, 0.0), gaussians(150, 1.5)
    torch.manual_seed(0)
    fusion = CrossAgentFusion(refine_unmatched=refine_unmatched, absorb_matched=absorb_matched)
    with torch.no_grad():
        for p in fusion.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    empty = EmptyGaussian(weight=4.0)
    frame = cache_fusion_frame(fusion, ego, received, grid, 3.0)
    fast = fused_logits(fusion, *frame, grid=grid, empty=empty, radius_sigmas=3.0)
    full = splat(fusion(ego, received), grid, empty=empty, radius_sigmas=3.0, backend="torch")
    torch.testing.assert_close(fast, full, atol=1e-4, rtol=1e-4)
    grads = []
    for logits in (fast, full):
        fusion.zero_grad()
        (logits.softmax(-1)[..., 4].sum()).backward()
        grads.append(torch.cat([p.grad.flatten() for p in fusion.parameters() if p.grad is not None]))
    torch.testing.assert_close(grads[0], grads[1], atol=1e-4, rtol=1e-3)


def test_fusion_checkpoints_from_before_the_options_load_as_the_first_version() -> None:
    ckpt = _checkpoint()
    old = CrossAgentFusion(pooling="mean", hidden=16, semantic_proposal="uniform", refine_unmatched=False)
    ckpt["fusion"] = old.state_dict()
    ckpt["fusion_config"] = {k: v for k, v in old.config().items() if k not in ("semantic_proposal", "refine_unmatched", "absorb_matched")}
    module = fusion_from_checkpoint(ckpt)
    assert module.semantic_proposal == "uniform" and not module.refine_unmatched and module.absorb_matched


def test_joint_stage_trains_encoder_and_fusion_together_and_keep_starts_from_an_absorbing_fusion(tmp_path) -> None:
    """--matched keep from a checkpoint whose fusion absorbed: its weights load, the matched head starts at
    zero; --joint moves the encoder and the fusion in one stage, the naive encoder stays as it was."""
    import dataclasses

    from vogs_cp.agents.tools.training import train
    from vogs_cp.errors import VogsCpError
    from vogs_cp.scenarios.synth.generate import generate_town

    data = tmp_path / "ds"
    generate_town(data, seed=5, n_cavs=2, n_frames=1, splits={"train": 1}, image_size=(64, 48), progress=False)
    overrides = {"embed_dim": 16, "num_blocks": 1, "feature_dim": 8, "backbone_channels": (8, 8, 8, 8)}
    single = TrainConfig(stage="single", data=str(data), out=str(tmp_path / "s.pt"), steps=1, warmup=1,
                         num_gaussians=64, image_size=(64, 48), encoder_overrides=overrides, val_split=None)
    train(single)
    collab = dataclasses.replace(single, stage="collab", init=str(tmp_path / "s.pt"), out=str(tmp_path / "c.pt"))
    train(collab)
    train(dataclasses.replace(collab, fusion="naive", init=str(tmp_path / "c.pt")))
    base = load_checkpoint(tmp_path / "c.pt")
    assert base["fusion_config"]["absorb_matched"] is True

    keep = dataclasses.replace(collab, init=str(tmp_path / "c.pt"), out=str(tmp_path / "k.pt"), matched="keep",
                               steps=2, lr=1e-2)
    train(keep)
    kept = load_checkpoint(tmp_path / "k.pt")
    assert kept["fusion_config"]["absorb_matched"] is False and any(k.startswith("matched.") for k in kept["fusion"])
    assert torch.equal(kept["encoder"]["empty_weight"], base["encoder"]["empty_weight"])  # the encoder frozen

    joint = dataclasses.replace(keep, init=str(tmp_path / "k.pt"), out=str(tmp_path / "j.pt"), joint=True)
    train(joint)
    both = load_checkpoint(tmp_path / "j.pt")
    assert "collab-learned-joint" in both["history"]
    # the same stage again from it: the earlier run's entry stays, numbered; a resume replaces its own entry
    again_cfg = dataclasses.replace(joint, init=str(tmp_path / "j.pt"), out=str(tmp_path / "j2.pt"), steps=1)
    train(again_cfg)
    train(dataclasses.replace(again_cfg, steps=2), resume=True)
    again = load_checkpoint(tmp_path / "j2.pt")
    assert set(again["history"]) == {*both["history"], "collab-learned-joint.1"}
    assert again["history"]["collab-learned-joint.1"] == both["history"]["collab-learned-joint"]
    assert again["history"]["collab-learned-joint"]["metrics"]["steps"] == 2
    assert any(not torch.equal(both["encoder"][k], kept["encoder"][k]) for k in kept["encoder"])
    assert any(not torch.equal(both["fusion"][k], kept["fusion"][k]) for k in kept["fusion"])
    assert all(torch.equal(both["naive_encoder"][k], base["naive_encoder"][k]) for k in base["naive_encoder"])
    assert fusion_from_checkpoint(both).absorb_matched is False
    with pytest.raises(VogsCpError, match="--joint"):
        train(dataclasses.replace(joint, fusion="naive", matched=None))
    with pytest.raises(VogsCpError, match="--matched"):
        train(dataclasses.replace(keep, fusion="naive"))
    # the joint loss is the fused scene's plus --single-weight times the ego's own Gaussians' on its own GT
    from vogs_cp.agents.tools.training import _collab_stage
    from vogs_cp_core import VoxelGrid
    from vogs_cp_core.losses import occupancy_loss

    losses, outputs = {}, {}
    for weight in (0.0, 2.0):
        stage, _, frames = _collab_stage(dataclasses.replace(joint, single_weight=weight),
                                         base=load_checkpoint(tmp_path / "j.pt"), grid=VoxelGrid(),
                                         device=torch.device("cpu"))
        with torch.no_grad():
            losses[weight] = float(stage.loss(stage.net, [frames[0]]))
            outputs[weight] = stage.net([frames[0]])[0]  # (fused logits, own logits or None)
    assert outputs[0.0][1] is None
    own_loss = float(occupancy_loss(outputs[2.0][1], frames[0].gt_ego))
    assert own_loss > 0 and losses[2.0] == pytest.approx(losses[0.0] + 2.0 * own_loss, rel=1e-5)
    # --single-gt collab scores the ego's own Gaussians on the collaborative GT instead (the `single` column's)
    stage, _, _ = _collab_stage(dataclasses.replace(joint, single_weight=2.0, single_gt="collab"),
                                base=load_checkpoint(tmp_path / "j.pt"), grid=VoxelGrid(), device=torch.device("cpu"))
    with torch.no_grad():
        on_collab = float(stage.loss(stage.net, [frames[0]]))
    collab_own = float(occupancy_loss(outputs[2.0][1], frames[0].gt_collab))
    assert not torch.equal(frames[0].gt_collab, frames[0].gt_ego)
    assert on_collab == pytest.approx(losses[0.0] + 2.0 * collab_own, rel=1e-5)
    assert on_collab != pytest.approx(losses[2.0], rel=1e-4)
    with pytest.raises(VogsCpError, match="--single-gt must be one of ego, collab"):
        train(dataclasses.replace(joint, single_gt="both"))
    with pytest.raises(VogsCpError, match="--single-gt collab: .* for --joint runs only"):
        train(dataclasses.replace(keep, single_gt="collab"))
    with pytest.raises(VogsCpError, match="--single-gt collab needs --single-weight > 0"):
        train(dataclasses.replace(joint, single_gt="collab", single_weight=0.0))
    with pytest.raises(VogsCpError, match="--budget-augment cuts"):
        train(dataclasses.replace(keep, fusion="naive", matched=None, budget_augment=0.5))
    with pytest.raises(VogsCpError, match="a probability from 0 to 1"):
        train(dataclasses.replace(keep, budget_augment=1.5))


def test_budget_cut_keeps_the_lacks_rare_prefix_of_each_set_in_training_steps_only() -> None:
    from vogs_cp.agents.tools.training import BUDGET_SHARE, CavSample, _BudgetCut
    from vogs_cp.protocol.visibility import ReceiverView, lacks_order
    from vogs_cp_core import Gaussians, random_quaternions

    gen = torch.Generator().manual_seed(2)

    def gaussians(n: int) -> Gaussians:
        sem = torch.rand(n, 13, generator=gen)
        sem[:, 12] = 0
        return Gaussians((torch.rand(n, 3, generator=gen) - 0.5) * 30, torch.rand(n, 3, generator=gen) * 0.3 + 0.05,
                         random_quaternions(n, generator=gen), torch.rand(n, generator=gen), sem)

    k = torch.tensor([[100.0, 0, 32, 0], [0, 100.0, 24, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    to_cam = torch.tensor([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]])  # x forward -> z
    ego = CavSample("1", torch.zeros(4, 3, 48, 64, dtype=torch.uint8), (k @ to_cam).expand(4, 4, 4).clone(),
                    torch.eye(4, dtype=torch.float64))
    sets = [gaussians(200), gaussians(120)]
    cut = _BudgetCut(1.0, seed=0)
    with torch.no_grad():
        assert cut(sets, ego) is sets  # validation: the whole sets
    out = cut(sets, ego)
    view = ReceiverView(ego.lidar_to_image.double(), torch.tensor([[64.0, 48.0]] * 4, dtype=torch.float64))
    for g, kept in zip(sets, out):
        n = len(kept)
        assert BUDGET_SHARE[0] * len(g) - 1 <= n <= BUDGET_SHARE[1] * len(g) + 1
        first = torch.sort(lacks_order(g, view, rare=True)[:n]).values
        assert torch.equal(kept.means, g.means[first])
    assert _BudgetCut(0.0, seed=0)(sets, ego) is sets


def test_the_ablation_cache_is_kept_per_shipped_checkpoint(tmp_path, monkeypatch) -> None:
    """Fine-tunes of one shipped checkpoint are never read as another's: the folder follows its bytes."""
    from vogs_cp.agents import checkpoints as ck
    from vogs_cp.agents.tools import ablation

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    shipped = tmp_path / "vogs_cp.pt"
    monkeypatch.setattr(ck, "shipped_checkpoint", lambda: shipped)
    shipped.write_bytes(b"one")
    first = ablation.default_dir()
    shipped.write_bytes(b"two")
    second = ablation.default_dir()
    assert first.parent == second.parent and first != second
    shipped.write_bytes(b"one")
    assert ablation.default_dir() == first
