"""`vogs-cp eval --table bev` and `--table volume` on a tiny generated split (2 and 3 CAVs, one frame each) and
an untrained tiny checkpoint: each writes its rows with their columns, they agree with Table 1's scoring, and
bad flags are refused naming the flag."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from vogs_cp.agents.checkpoints import CHECKPOINT_FORMAT, save_checkpoint
from vogs_cp.agents.cli import eval as eval_cli
from vogs_cp.agents.tools import evaluate as ev
from vogs_cp.cli import main as cli_main
from vogs_cp_core.encoder import EncoderConfig, GaussianEncoder
from vogs_cp_core.fusion import CrossAgentFusion

TINY = EncoderConfig(num_gaussians=32, embed_dim=16, num_blocks=1, feature_dim=8, backbone_channels=(8, 8, 8, 8),
                     image_size=(32, 24))


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    """(dataset root, checkpoint path): a test split of 2 towns (2 and 3 CAVs), an untrained checkpoint with
    every variant (naive encoder and learned fusion)."""
    from vogs_cp.scenarios.synth.generate import generate_town
    from vogs_cp.scenarios.synth.render import LidarSpec

    root = tmp_path_factory.mktemp("eval-tables")
    data = root / "ds"
    generate_town(data, seed=5, n_cavs=(2, 3), n_frames=1, splits={"test": 2}, image_size=(32, 24), progress=False,
                  lidar=LidarSpec(channels=16, n_azimuth=256), workers=1)
    torch.manual_seed(0)
    encoder, naive, fusion = GaussianEncoder(TINY), GaussianEncoder(TINY), CrossAgentFusion(pooling="mean", hidden=16)
    ckpt = {"format": CHECKPOINT_FORMAT, "encoder_config": TINY.to_dict(), "encoder": encoder.state_dict(),
            "naive_encoder": naive.state_dict(), "fusion_config": fusion.config(), "fusion": fusion.state_dict(),
            "splat": {"radius_sigmas": 3.0}, "history": {}}
    save_checkpoint(root / "tiny.pt", ckpt)
    return data, root / "tiny.pt"


def _samples(data):
    from vogs_cp.agents.tools.training import load_samples
    from vogs_cp_core import VoxelGrid

    return load_samples(data, split="test", image_size=TINY.image_size, grid=VoxelGrid(), egos="dataset")


def test_the_cli_knows_the_tables_of_the_evaluation():
    assert eval_cli.TABLES == ev.TABLES


def test_bev_table_rows_and_the_nearest_cav(split, tmp_path):
    from vogs_cp.agents.checkpoints import load_checkpoint

    data, ckpt_path = split
    out = tmp_path / "bev"
    assert cli_main(["eval", "--table", "bev", "--data", str(data), "--ckpt", str(ckpt_path), "--out", str(out)]) == 0
    payload = json.loads(out.with_suffix(".json").read_text())
    assert payload["table"] == "bev" and payload["agents_in_range"] == [2, 3]
    rows = payload["rows"]
    assert all(list(r) == list(ev.BEV_COLUMNS) for r in rows)
    ours = [(r["method"], r["agents"]) for r in rows if not r["method"].startswith("paper")]
    assert ours == [("single", "1"), *[(v, a) for a in ("2", "up to 3") for v in ("zero-shot", "naive", "learned")]]
    paper = {(r["method"], r["agents"]): r for r in rows if r["method"].startswith("paper")}
    assert paper[("paper: ours, learned", "2")]["vehicle"] == 70.25
    assert paper[("paper: ours, learned", "up to 7")]["other"] == 80.19
    assert paper[("paper: CoBEVT", "2")]["other"] is None
    assert "| paper: CoHFF | up to 7 | 64.44 | 57.28 | 45.89 |" in out.with_suffix(".md").read_text()

    # "2" is Table 1's scoring of the ego with its nearest CAV alone; "all" is Table 1's own
    samples = _samples(data)
    ckpt = load_checkpoint(ckpt_path)
    nearest = [dataclasses.replace(s, others=tuple(s.others[i] for i in ev.nearest_sender(s))) for s in samples]
    assert [len(s.others) for s in nearest] == [1, 1]
    results = payload["results"]
    assert _jsonable(ev.evaluate(ckpt, nearest)) == results["2"]
    assert _jsonable(ev.evaluate(ckpt, samples)) == results["all"]
    three = samples[1]
    dist = [float(torch.linalg.norm(o.lidar_to_world[:2, 3] - three.ego.lidar_to_world[:2, 3])) for o in three.others]
    assert ev.nearest_sender(three) == (dist.index(min(dist)),)


def _jsonable(results: dict) -> dict:
    return json.loads(json.dumps(results, default=str))


def test_volume_table_rows_and_the_packets_of_a_run(split, tmp_path):
    from vogs_cp.agents.checkpoints import load_checkpoint

    data, ckpt_path = split
    out = tmp_path / "volume"
    assert cli_main(["eval", "--table", "volume", "--data", str(data), "--ckpt", str(ckpt_path),
                     "--out", str(out)]) == 0
    payload = json.loads(out.with_suffix(".json").read_text())
    rows = payload["rows"]
    assert all(list(r) == list(ev.VOLUME_COLUMNS) for r in rows)
    assert [(r["gaussians"], r["codec"]) for r in rows] == [(32, "f32"), (32, "compact"), (8, "f32"), (8, "compact")]
    assert all(r["messages"] == 1 + 2 for r in rows)  # one packet of each CAV to its town's ego
    for r in rows:
        assert 0 < r["gaussians_per_message"] <= r["gaussians"]
        assert r["mb_per_message"] * 1e6 == pytest.approx(r["bytes_per_gaussian"] * r["gaussians_per_message"])
    f32 = rows[0]
    assert 96 < f32["bytes_per_gaussian"] < 96 + 2000 / f32["gaussians_per_message"]  # 24 floats + header, signature
    # at the checkpoint's own count, f32 packets decode to what the ego fuses in Table 1's learned column
    table1 = ev.evaluate(load_checkpoint(ckpt_path), _samples(data))
    assert (f32["iou"], f32["miou"]) == (table1["learned"]["iou"], table1["learned"]["miou"])
    assert (f32["iou_single"], f32["miou_single"]) == (table1["single"]["iou"], table1["single"]["miou"])
    text = out.with_suffix(".md").read_text()
    assert "| 32 | f32 |" in text and "| 25,600 | 1.07 | 72.87 | 37.44 |" in text and "| 6,400 | 0.27 |" in text

    assert cli_main(["eval", "--table", "volume", "--data", str(data), "--ckpt", str(ckpt_path), "--out", str(out),
                     "--gaussians", "16", "--codecs", "f16", "--max-frames", "1"]) == 0
    (row,) = json.loads(out.with_suffix(".json").read_text())["rows"]
    assert (row["gaussians"], row["codec"], row["messages"]) == (16, "f16", 1)


def test_most_opaque_keeps_the_n_most_opaque_in_their_order():
    from vogs_cp_core import Gaussians

    n = 6
    g = Gaussians(torch.zeros(n, 3), torch.full((n, 3), 0.5), torch.tensor([[1.0, 0, 0, 0]] * n),
                  torch.tensor([0.3, 0.9, 0.1, 0.8, 0.5, 0.2]), torch.full((n, 13), 1 / 13))
    assert ev.most_opaque(g, 3).opacities.tolist() == pytest.approx([0.9, 0.8, 0.5])
    assert ev.most_opaque(g, None) is g and ev.most_opaque(g, 9) is g


@pytest.mark.parametrize(("argv", "message"), [
    (["--table", "bev", "--gaussians", "8"], "--gaussians: only --table volume takes it, not --table bev"),
    (["--codecs", "f32", "--gaussians", "8"], "--gaussians and --codecs: only --table volume takes them"),
    (["--table", "volume", "--gaussians", "0"], "--gaussians must be at least 1, got 0"),
    (["--table", "volume", "--gaussians", "8,8"], "--gaussians: '8' repeats '8'"),
    (["--table", "volume", "--gaussians", "64"], "--gaussians 64: the checkpoint's encoder makes 32 Gaussians"),
    (["--table", "volume", "--codecs", "f64"], "--codecs: 'f64' is not one of f32, f16, compact"),
    (["--table", "bev", "--max-frames", "0"], "--max-frames must be at least 1, got 0"),
    (["--table", "bev", "--ablation-dir", "x"], "--ablation-dir: only --table ablation takes it, not --table bev"),
])
def test_bad_flags_are_refused_naming_the_flag(split, capsys, argv, message):
    data, ckpt_path = split
    assert cli_main(["eval", "--data", str(data), "--ckpt", str(ckpt_path), *argv]) == 2
    assert message in capsys.readouterr().err


def test_every_table_but_bev_needs_data(capsys):
    assert cli_main(["eval", "--table", "volume"]) == 2
    assert "--table volume needs --data" in capsys.readouterr().err
    assert cli_main(["eval"]) == 2
    assert "--table table1 needs --data" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli_main(["eval", "--table", "bevv", "--data", "x"])
    assert "invalid choice: 'bevv'" in capsys.readouterr().err


def test_without_data_the_bev_table_generates_its_split_into_the_cache_once(split, monkeypatch, tmp_path):
    from vogs_cp.scenarios import cache_root
    from vogs_cp.scenarios import default as default_module

    _, ckpt_path = split
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.setattr(ev, "BEV_SPLIT", {**ev.BEV_SPLIT, "name": "bev-tiny", "seed": 5, "n_frames": 1,
                                          "frame_step": 1, "n_cavs": (2, 2), "splits": {"test": 1},
                                          "image_size": (32, 24)})  # 2 CAV frames
    calls = []
    real = default_module.generate_town
    monkeypatch.setattr(default_module, "generate_town", lambda *a, **k: calls.append(a) or real(*a, **k))
    out = tmp_path / "bev"
    for _ in range(2):
        assert cli_main(["eval", "--table", "bev", "--ckpt", str(ckpt_path), "--out", str(out)]) == 0
    payload = json.loads(out.with_suffix(".json").read_text())
    assert payload["data"] == str(cache_root() / f"bev-tiny-v{default_module.GENERATOR_VERSION}")
    assert payload["agents_in_range"] == [2] and len(calls) == 1


def test_ablation_table_rows_made_and_missing(split, tmp_path):
    """--table ablation: the reference and the inference-only rows from --ckpt, a fine-tuned row from
    --ablation-dir, the rows not made listed with the command that makes them, the paper's rows beside."""
    from vogs_cp.agents.checkpoints import load_checkpoint
    from vogs_cp.agents.tools import ablation

    data, ckpt_path = split
    folder = tmp_path / "abl"
    ckpt = load_checkpoint(ckpt_path)
    wide = {**ckpt, "fusion_config": {**ckpt["fusion_config"], "radius": 0.8}}  # as --fusion-radius 0.8 writes it
    wide["history"] = {"collab-learned": {"metrics": {"steps": 3}}}
    save_checkpoint(folder / "ft-rho0.8.pt", wide)
    out = tmp_path / "ablation"
    assert cli_main(["eval", "--table", "ablation", "--data", str(data), "--ckpt", str(ckpt_path),
                     "--ablation-dir", str(folder), "--out", str(out)]) == 0
    payload = json.loads(out.with_suffix(".json").read_text())
    rows = {r["row"]: r for r in payload["rows"]}
    assert list(rows) == [r.name for r in ablation.ROWS]
    assert all(list(r)[:len(ablation.COLUMNS)] == list(ablation.COLUMNS) for r in rows.values())

    samples = _samples(data)
    table1 = _jsonable(ev.evaluate(ckpt, samples))
    ref = rows["shipped"]
    assert (ref["gaussians"], ref["radius"], ref["pooling"], ref["steps"]) == (32, 0.4, "mean", "0")
    assert (ref["iou"], ref["miou"]) == (table1["learned"]["iou"], table1["learned"]["miou"])
    assert (ref["iou_single"], ref["miou_single"]) == (table1["single"]["iou"], table1["single"]["miou"])
    wide_table1 = _jsonable(ev.evaluate(wide, samples))
    for name in ("rho0.8-inference", "ft-rho0.8"):  # the same weights at rho 0.8: the same scores
        assert rows[name]["radius"] == 0.8
        assert (rows[name]["iou"], rows[name]["miou"]) == (wide_table1["learned"]["iou"], wide_table1["learned"]["miou"])
    assert rows["ft-rho0.8"]["steps"] == "3 fusion" and rows["ft-rho0.8"]["ckpt"] == str(folder / "ft-rho0.8.pt")
    assert rows["mean-inference"]["pooling"] == "mean"
    for name in ("ft-ref", "ft-mean", "ft-rho0.8-mean", "ft-2400"):
        assert rows[name]["iou"] is None and rows[name]["missing"]
    assert len(rows["ft-2400"]["missing"]) == 3 and "--num-gaussians 2400" in rows["ft-2400"]["missing"][0]
    assert "--pooling mean" in rows["ft-mean"]["missing"][0]
    text = out.with_suffix(".md").read_text()
    assert "| paper | 25,600 | 0.4 | attention | | | | 72.87 | 37.44 |" in text
    assert "not made: `python -m vogs_cp.agents.tools.ablation --data DATA --rows ft-mean`" in text


def test_ablation_graft_puts_a_fusion_beside_an_encoder(split, tmp_path):
    from vogs_cp.agents.checkpoints import load_checkpoint
    from vogs_cp.agents.tools import ablation

    _, ckpt_path = split
    ckpt = load_checkpoint(ckpt_path)
    bare = {k: v for k, v in ckpt.items() if k not in ("fusion", "fusion_config")}
    save_checkpoint(tmp_path / "bare.pt", bare)
    assert ablation.main(["--graft", str(tmp_path / "bare.pt"), str(ckpt_path), str(tmp_path / "g.pt")]) == 0
    grafted = load_checkpoint(tmp_path / "g.pt")
    assert grafted["fusion_config"] == ckpt["fusion_config"]
    assert all(torch.equal(grafted["fusion"][k], v) for k, v in ckpt["fusion"].items())
