"""The layering of the code (docs/DESIGN.md, "Layout"), read from the source: who may import whom, how long a
runtime function may grow, and that the code cites only documents inside the repository."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
# import name -> folder
PACKAGES = {"vogs_cp.agents": "agents", "vogs_cp.broker": "broker", "vogs_cp.protocol": "protocol",
            "vogs_cp.scenarios": "scenarios", "vogs_cp_core": "vogs_cp_core", "vogs_cp": "vogs_cp"}
MAX_RUNTIME_FUNCTION_LINES = 60


def modules(folder: str) -> list[Path]:
    return sorted(p for p in (ROOT / folder).rglob("*.py") if "weights" not in p.parts)


def imported(path: Path) -> set[str]:
    """Every module a file imports, at its top or inside functions (relative imports resolved)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"{path}: relative import (the project imports absolutely)"
            names.add(node.module)
            names |= {f"{node.module}.{alias.name}" for alias in node.names}
    return names


def offenders(folder: str, forbidden: tuple[str, ...]) -> list[str]:
    found = []
    for path in modules(folder):
        for name in imported(path):
            if any(name == f or name.startswith(f + ".") for f in forbidden):
                found.append(f"{path.relative_to(ROOT)} imports {name}")
    return found


def test_the_import_walker_sees_imports_inside_functions(tmp_path):
    probe = tmp_path / "probe.py"
    probe.write_text("import os\n\ndef f():\n    from vogs_cp.agents.tools import sweep\n")
    assert {"os", "vogs_cp.agents.tools", "vogs_cp.agents.tools.sweep"} <= imported(probe)


@pytest.mark.parametrize(
    ("folder", "forbidden"),
    [
        ("agents/runtime", ("vogs_cp.agents.tools", "vogs_cp.agents.cli", "vogs_cp.agents.launch")),
        ("agents/launch", ("vogs_cp.agents.tools", "vogs_cp.agents.cli")),
        ("agents/tools", ("vogs_cp.agents.cli",)),
        ("vogs_cp_core", ("vogs_cp", "zenoh", "rerun")),
        ("protocol", ("zenoh", "vogs_cp.agents", "vogs_cp.broker", "vogs_cp.scenarios")),
        ("scenarios", ("zenoh", "vogs_cp.agents", "vogs_cp.broker", "vogs_cp.protocol")),
        ("broker", ("vogs_cp.agents", "vogs_cp.scenarios")),
    ],
)
def test_layers_import_only_downwards(folder, forbidden):
    assert offenders(folder, forbidden) == []


def test_the_vehicle_runtime_loads_weights_without_the_trainer():
    assert offenders("agents/runtime", ("vogs_cp.agents.tools.training",)) == []
    assert "vogs_cp.agents.checkpoints" in imported(ROOT / "agents/runtime/models.py")


def test_no_command_imports_another():
    commands = {f"vogs_cp.agents.cli.{p.stem}" for p in modules("agents/cli") if p.stem != "__init__"}
    for path in modules("agents/cli"):
        own = f"vogs_cp.agents.cli.{path.stem}"
        assert not (imported(path) & (commands - {own})), path


def test_runtime_functions_fit_on_a_screen():
    long = []
    for path in modules("agents/runtime"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_RUNTIME_FUNCTION_LINES:
                    long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name} ({lines} lines)")
    assert long == []


def test_code_cites_only_documents_in_the_repository():
    assert (ROOT / "docs" / "DESIGN.md").is_file()
    cites = re.compile(r"(\.\./shared|shared/DESIGN|(?<![/\w])DESIGN\.md)")
    found = []
    for folder in ("agents", "broker", "protocol", "scenarios", "vogs_cp_core", "vogs_cp", "bench"):
        for path in modules(folder):
            for number, line in enumerate(path.read_text().splitlines(), start=1):
                if cites.search(line):
                    found.append(f"{path.relative_to(ROOT)}:{number}: {line.strip()}")
    assert found == []
    for doc in re.findall(r"docs/[\w/.-]+\.md", "\n".join(p.read_text() for f in ("agents", "scenarios")
                                                          for p in modules(f))):
        assert (ROOT / doc).is_file(), doc
