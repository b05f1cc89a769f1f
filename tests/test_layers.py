"""The layers of docs/architecture.md, stated as import-linter contracts in pyproject.toml and
checked on grimp's import graph (imports inside functions and relative ones included).

`make test` runs `lint-imports` itself; here: the contracts hold, every module is covered by one,
and they catch the import forms a hand-written check missed.
"""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import grimp
import pytest

ROOT = Path(__file__).resolve().parent.parent
CONFIG = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")


def lint_imports(cwd: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(LINT_IMPORTS), "--no-cache", *args], cwd=cwd, capture_output=True, text=True,
        env={"PYTHONPATH": str(cwd), "PATH": "/usr/bin:/bin"},
    )  # fmt: skip


def test_the_project_keeps_every_contract():
    result = lint_imports(ROOT)
    assert result.returncode == 0, result.stdout[-3000:]


def test_every_module_is_the_source_of_a_layer_contract():
    """A module no contract names would be checked by none (a package root holding only its
    docstring and version is no layer)."""
    graph = grimp.build_graph(*CONFIG["root_packages"])
    sources = [source for contract in CONFIG["contracts"] if contract["id"] != "car"
               for source in contract["source_modules"]]  # fmt: skip
    covered = {m for m in graph.modules if any(m == s or m.startswith(s + ".") for s in sources)}
    roots = set(CONFIG["root_packages"])
    assert sorted(graph.modules - covered - roots) == []
    assert all(graph.find_modules_directly_imported_by(root) == set() for root in roots - covered)


def _project(where: Path, sources: dict[str, str]) -> Path:
    """A throwaway project: our packages' names, our contracts, every module they name, and the
    given sources."""
    lines = ["[tool.importlinter]", 'root_packages = ["edge", "runtime", "export", "benchmarks"]',
             "include_external_packages = true"]  # fmt: skip
    for contract in CONFIG["contracts"]:
        lines += ["[[tool.importlinter.contracts]]", *(f"{k} = {_toml(v)}" for k, v in contract.items())]
    where.mkdir()
    (where / "pyproject.toml").write_text("\n".join(lines) + "\n")
    modules = {m for c in CONFIG["contracts"] for m in c["source_modules"]} | set(sources)
    modules |= {".".join(m.split(".")[:depth]) for m in modules for depth in range(1, m.count(".") + 1)}
    for module in sorted(modules):
        is_package = any(other.startswith(module + ".") for other in modules) or "." not in module
        path = where.joinpath(*module.split("."))
        path = path / "__init__.py" if is_package else path.with_suffix(".py")
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(sources.get(module, ""))
    return where


def _toml(value) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, list):
        return "[" + ", ".join(f'"{item}"' for item in value) + "]"
    return f'"{value}"'


@pytest.mark.parametrize(
    "modules, broken",
    [
        ({"runtime.loop": "from edge import preprocess_graph\n", "edge.preprocess_graph": ""}, "runtime"),
        ({"runtime.loop": "def step():\n    import torch\n"}, "runtime"),
        ({"edge.analysis": "from ..train import trainer\n", "edge.analysis.figures": "",
          "edge.train.trainer": ""}, "analysis"),
        ({"edge.sim.world": "import edge.models\n", "edge.models": ""}, "sim"),
        # Through a permitted layer: the base reaching the training stack fails the car.
        ({"runtime.loop": "import edge.camera\n", "edge.camera": "import matplotlib\n"}, "car"),
    ],
    ids=["from-package-import-module", "import-inside-a-function", "relative-in-an-init",
         "sim-imports-models", "indirect-into-the-car"],
)  # fmt: skip
def test_the_contracts_catch_each_form_of_a_forbidden_import(tmp_path, modules, broken):
    clean = lint_imports(_project(tmp_path / "clean", {}), "--contract", broken)
    assert clean.returncode == 0, clean.stdout[-2000:]
    result = lint_imports(_project(tmp_path / "broken", modules), "--contract", broken)
    assert result.returncode == 1, result.stdout[-2000:]  # that contract, and not another, is broken
