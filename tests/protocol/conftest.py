"""Decoded f32 tensors share the read-only message buffer by design; pytest would re-show torch's warning."""

import pytest


def pytest_collection_modifyitems(items):
    for item in items:
        if "tests/protocol/" in str(item.fspath).replace("\\", "/"):
            item.add_marker(pytest.mark.filterwarnings("ignore:The given NumPy array is not writable"))
