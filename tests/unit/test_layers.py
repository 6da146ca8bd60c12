"""The package's layers (docs/architecture.md): imports go one way, and only optional extras are imported late.

The import contracts live in pyproject.toml ([tool.importlinter]) and are checked by import-linter; a copy of
the package with one planted back-edge shows that the check can fail.
"""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = ROOT / "nldamp"
LINT = Path(sys.executable).with_name("lint-imports")

#: the optional extras a function may import when it needs them (pyproject.toml's extras), and what for
OPTIONAL = {"matplotlib": "plot", "pinocchio": "pinocchio", "mcap": "monitor", "rich": "monitor",
            "example_robot_data": "robots"}


def lint(root: Path, contract: str | None = None) -> subprocess.CompletedProcess[str]:
    """lint-imports on the package found first on the path under ``root``, with the contracts of ``root``."""
    env = {**os.environ, "PYTHONPATH": str(root), "COLUMNS": "200"}
    only = ["--contract", contract] if contract else []
    return subprocess.run([str(LINT), "--config", str(root / "pyproject.toml"), "--no-cache", *only], cwd=root,
                          env=env, capture_output=True, text=True, timeout=120, check=False)


def test_the_import_contracts_hold() -> None:
    run = lint(ROOT)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "2 kept, 0 broken" in run.stdout, run.stdout


@pytest.mark.parametrize(("module", "planted", "contract", "edge"), [
    ("model/base.py", "import nldamp.cli", "layers", "nldamp.model.base -> nldamp.cli"),  # the bottom to the top
    ("runtime/safety.py", "import nldamp.sim.plant", "layers", "nldamp.runtime.safety -> nldamp.sim.plant"),
    ("app/session.py", "import nldamp.testing", "layers", "nldamp.app.session -> nldamp.testing"),  # test code
    ("sim/world.py", "from nldamp.hal.zenoh import backend", "sim-uses-protocols",
     "nldamp.sim.world -> nldamp.hal.zenoh.backend"),
])
def test_a_planted_back_edge_breaks_its_contract(tmp_path: Path, module: str, planted: str, contract: str,
                                                 edge: str) -> None:
    shutil.copytree(PACKAGE, tmp_path / "nldamp", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    assert lint(tmp_path, contract).returncode == 0  # the copy is clean before the plant
    target = tmp_path / "nldamp" / module
    target.write_text(target.read_text() + f"\n{planted}  # planted by the test\n")
    run = lint(tmp_path, contract)
    assert run.returncode != 0 and "0 kept, 1 broken" in run.stdout, run.stdout
    assert edge in run.stdout, run.stdout


def late_imports(source: str) -> list[tuple[int, str]]:
    """(line, module) of every import statement inside a function body of one module's source."""
    found: list[tuple[int, str]] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        if in_function and isinstance(node, ast.Import):
            found.extend((node.lineno, alias.name) for alias in node.names)
        elif in_function and isinstance(node, ast.ImportFrom):
            found.append((node.lineno, "." * node.level + (node.module or "")))
        inside = in_function or isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef)
        for child in ast.iter_child_nodes(node):
            visit(child, inside)

    visit(ast.parse(source), False)
    return found


def test_functions_import_only_optional_extras_and_say_which() -> None:
    wrong = []
    for path in sorted(PACKAGE.rglob("*.py")):
        source = path.read_text()
        lines = source.splitlines()
        for lineno, module in late_imports(source):
            extra = OPTIONAL.get(module.split(".")[0])
            if extra is None or f"extra {extra}" not in lines[lineno - 1]:
                wrong.append(f"{path.relative_to(ROOT)}:{lineno} imports {module}"
                             + ("" if extra is None else f" without a comment naming 'extra {extra}'"))
    assert not wrong, "imports inside functions:\n" + "\n".join(wrong)


def test_the_late_import_check_sees_each_kind() -> None:
    source = "import os\n\ndef f():\n    import zenoh\n    class A:\n        def g(self):\n"
    source += "            from . import x\n"
    source += "class B:\n    import json\n"  # a class body is not a function
    assert late_imports(source) == [(4, "zenoh"), (7, ".")]
