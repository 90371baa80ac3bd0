"""The frame-YAML cache: msgpack copies under the user's cache, invalidated by edits, never trusted blindly."""

from __future__ import annotations

import os
import time

import opv2v_fixture as fx
import pytest

from vogs_cp.scenarios import ScenarioError, clear_memory_cache, load_frame, open_dataset
from vogs_cp.scenarios.cache import scenario_cache_dir
from vogs_cp.scenarios.dataset import load_lidar_pose

TS = fx.TIMESTAMPS[0]


def _scenario(root):
    return open_dataset(root).scenarios[0]


def _touch_later(path):
    later = time.time_ns() + 10_000_000
    os.utime(path, ns=(later, later))


def test_cached_frame_equals_parsed_frame(mini):
    s = _scenario(mini)
    parsed = load_frame(s, "650", TS, images=False)
    cache = scenario_cache_dir(s.path, "yaml") / f"650_{TS}.msgpack"
    assert cache.is_file()
    clear_memory_cache()  # the next read comes from the msgpack file
    cached = load_frame(s, "650", TS, images=False)
    assert cached.lidar_pose == parsed.lidar_pose and cached.vehicles == parsed.vehicles
    assert [c.intrinsic.tolist() for c in cached.cameras] == [c.intrinsic.tolist() for c in parsed.cameras]
    assert (cached.lidar_to_world == parsed.lidar_to_world).all()
    assert sorted(p.name for p in s.path.iterdir()) == sorted([*s.cav_ids, "data_protocol.yaml"])  # nothing beside


def test_edited_yaml_is_parsed_again(mini):
    s = _scenario(mini)
    before = load_lidar_pose(s, "650", TS)
    path = s.cav_path("650") / f"{TS}.yaml"
    path.write_text(path.read_text().replace("lidar_pose: [20.0, 20.0, 1.9,", "lidar_pose: [21.5, 20.0, 1.9,"))
    _touch_later(path)
    after = load_lidar_pose(s, "650", TS)
    assert float(after[0, 3]) == pytest.approx(21.5)
    assert float(before[0, 3]) == pytest.approx(20.0)
    clear_memory_cache()
    assert float(load_lidar_pose(s, "650", TS)[0, 3]) == pytest.approx(21.5)  # the rewritten cache


def test_corrupt_cache_file_is_ignored(mini, caplog):
    s = _scenario(mini)
    expected = load_frame(s, "641", TS, images=False).lidar_pose
    (scenario_cache_dir(s.path, "yaml") / f"641_{TS}.msgpack").write_bytes(b"\xc1 not msgpack")
    clear_memory_cache()
    assert load_frame(s, "641", TS, images=False).lidar_pose == expected
    assert "ignoring unreadable YAML cache" in caplog.text


def _edit_then_fail_naming_the_file(s, edit, match: str) -> None:
    """CAV 650's frame YAML rewritten by ``edit`` (a later mtime): load_frame fails with ``match``, naming it."""
    path = s.cav_path("650") / f"{TS}.yaml"
    path.write_text(edit(path.read_text()))
    _touch_later(path)
    with pytest.raises(ScenarioError, match=match) as info:
        load_frame(s, "650", TS, images=False)
    assert str(path) in str(info.value)


def test_corrupt_yaml_still_fails_after_a_good_read(mini):
    s = _scenario(mini)
    load_frame(s, "650", TS, images=False)
    _edit_then_fail_naming_the_file(s, lambda text: "lidar_pose: [1, 2\n", "corrupt YAML")


def test_unwritable_cache_place_reads_without_a_cache(mini):
    s = _scenario(mini)
    place = scenario_cache_dir(s.path, "yaml")
    place.parent.mkdir(parents=True)
    place.write_text("a file where the cache folder would go")
    frame = load_frame(s, "650", TS, images=False)
    assert frame.cav_id == "650"
    assert place.is_file()


def test_flawed_vehicles_still_fail_the_frame(mini):
    """The vehicles are built on first use, but a list that would not read fails load_frame as before."""
    s = _scenario(mini)
    assert "vehicles" not in load_frame(s, "650", TS, images=False).__dict__  # not built until asked for
    _edit_then_fail_naming_the_file(
        s, lambda text: text.replace("location: [15.0, 22.0, 0.0]", "location: [15.0, 22.0]"),
        "'location' must be \\[3\\] finite numbers")


def test_kept_pose_is_a_copy_and_a_deleted_yaml_fails(mini):
    s = _scenario(mini)
    first = load_lidar_pose(s, "650", TS)
    first[0, 3] = -1.0  # the caller's tensor, not the one kept
    assert float(load_lidar_pose(s, "650", TS)[0, 3]) == pytest.approx(20.0)
    path = s.cav_path("650") / f"{TS}.yaml"
    path.unlink()
    with pytest.raises(ScenarioError, match="YAML is missing"):
        load_lidar_pose(s, "650", TS)
