"""Generated towns in the user cache: the embedded default scenario (cached by version and seed, safe under
concurrent first use) and cached_town."""

from __future__ import annotations

import threading

from vogs_cp.scenarios import cache_root, default_scenario, open_dataset
from vogs_cp.scenarios import default as default_module
from vogs_cp.scenarios.default import cached_town
from vogs_cp.scenarios.synth import generate as generate_module
from vogs_cp.scenarios.synth.render import LidarSpec


def _tiny_generator(calls):
    real = generate_module.generate_town

    def fake(out_dir, **kwargs):
        calls.append(out_dir)
        kwargs.update(n_frames=1, image_size=(32, 24), lidar=LidarSpec(channels=8, n_azimuth=64), workers=1)
        return real(out_dir, **kwargs)

    return fake


def test_cache_root_honours_xdg(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert cache_root() == tmp_path / "vogs-cp"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_root() == tmp_path / "home" / ".cache" / "vogs-cp"


def test_generated_once_then_reused(monkeypatch, tmp_path):
    calls = []
    monkeypatch.setattr(default_module, "generate_town", _tiny_generator(calls))
    root = default_scenario(cache_dir=tmp_path, progress=False)
    (s,) = open_dataset(root).scenarios
    assert (s.split, len(s.cav_ids)) == ("test", 3)
    assert default_scenario(cache_dir=tmp_path, progress=False) == root
    assert len(calls) == 1
    # a new generator version is a new folder, generated afresh
    monkeypatch.setattr(default_module, "GENERATOR_VERSION", default_module.GENERATOR_VERSION + 1)
    newer = default_scenario(cache_dir=tmp_path, progress=False)
    assert newer != root and len(calls) == 2
    assert not list(tmp_path.glob(".*-tmp-*"))  # no temporary folders left behind


def test_concurrent_first_use_gives_one_complete_folder(monkeypatch, tmp_path):
    calls = []
    monkeypatch.setattr(default_module, "generate_town", _tiny_generator(calls))
    results, errors = [], []

    def use():
        try:
            results.append(default_scenario(cache_dir=tmp_path, progress=False))
        except Exception as exc:  # noqa: BLE001 - the test reports any failure of either caller
            errors.append(exc)

    threads = [threading.Thread(target=use) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert len(set(results)) == 1
    assert len(open_dataset(results[0]).scenarios[0].timestamps) == 1
    assert not list(tmp_path.glob(".*-tmp-*"))


def test_finding_the_default_scenario_loads_neither_the_generator_nor_numba():
    """Every run's launcher resolves the default scenario before it starts any process: the generator
    (and numba with it) loads only when a scenario is generated."""
    import subprocess
    import sys

    code = ("import sys; import vogs_cp.scenarios.default, vogs_cp.agents.launch.resolve; "
            "from vogs_cp.scenarios import GENERATOR_VERSION, DEFAULT_IMAGE_SIZE; "
            "print(sorted(m for m in ('numba', 'vogs_cp.scenarios.synth.generate') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


def test_a_cached_town_is_generated_once_per_set_of_arguments(monkeypatch, tmp_path):
    calls = []
    monkeypatch.setattr(default_module, "generate_town", _tiny_generator(calls))
    args = dict(seed=5, n_cavs=(2, 3), n_frames=1, splits={"test": 2}, image_size=(32, 24), cache_dir=tmp_path,
                progress=False)
    root = cached_town("mixed", **args)
    assert root == tmp_path / f"mixed-v{default_module.GENERATOR_VERSION}"
    assert [len(s.cav_ids) for s in open_dataset(root).scenarios] == [2, 3]
    assert cached_town("mixed", **args) == root and len(calls) == 1
    assert cached_town("mixed", **{**args, "seed": 6}) == root and len(calls) == 2  # other arguments: made afresh
    assert not list(tmp_path.glob(".*-tmp-*"))
