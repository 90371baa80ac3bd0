"""The typed stubs of the lazy package facades (protocol/__init__.pyi, scenarios/__init__.pyi) name exactly what
the facades export, from the same modules: IDEs and static readers see every call behind them."""

import ast
import importlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("package, stub", [("vogs_cp.protocol", "protocol/__init__.pyi"),
                                           ("vogs_cp.scenarios", "scenarios/__init__.pyi")])
def test_the_stub_names_every_lazy_export_from_its_module(package, stub):
    exports = importlib.import_module(package)._EXPORTS
    tree = ast.parse((ROOT / stub).read_text())
    imported = {alias.asname or alias.name: node.module for node in tree.body if isinstance(node, ast.ImportFrom)
                for alias in node.names}
    assert imported == exports
    (listed,) = [node.value for node in tree.body if isinstance(node, ast.Assign)
                 and [t.id for t in node.targets] == ["__all__"]]
    assert ast.literal_eval(listed) == sorted(exports)
    for name, module in exports.items():  # each name is there, in the module the facade says
        assert hasattr(importlib.import_module(module), name), (name, module)
