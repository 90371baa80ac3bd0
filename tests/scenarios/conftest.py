from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

import opv2v_fixture as fx  # noqa: E402

from vogs_cp.scenarios import clear_memory_cache  # noqa: E402


@pytest.fixture()
def mini(tmp_path):
    """The hand-written dataset root, fresh for each test (tests may break it on purpose)."""
    fx.build(tmp_path / "opv2v")
    clear_memory_cache()
    yield tmp_path / "opv2v"
    clear_memory_cache()
