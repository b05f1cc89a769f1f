"""The layers of docs/architecture.md, checked on the source: what each package may import.

Every import counts, those inside functions too: a lazy import is still a dependency.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# Layer → the modules it is made of (a module belongs to the longest matching prefix).
LAYERS = {
    "base": ("edge", "edge.camera", "edge.errors", "edge.preprocess", "edge.metadata", "edge.episodes",
             "edge.synthetic_frames", "edge.verify"),
    "graphs": ("edge.preprocess_graph", "edge.input_noise"),
    "runtime": ("runtime",),
    "models": ("edge.models",),
    "export": ("export",),
    "sim": ("edge.sim",),
    "data": ("edge.data",),
    "train": ("edge.train",),
    "baselines": ("edge.baselines",),
    "analysis": ("edge.analysis",),
    "benchmarks": ("benchmarks",),
}  # fmt: skip
MAY_IMPORT = {
    "base": {"base"},
    "graphs": {"base"},  # built with onnx: the training and simulation side's, never the car's
    "runtime": {"base"},
    "models": {"base"},
    "export": {"base", "graphs", "models"},
    "sim": {"base", "graphs", "runtime"},
    "data": {"base", "graphs", "runtime"},
    "train": {"base", "models", "data"},
    "baselines": {"base", "runtime", "sim"},
    "analysis": {"base", "graphs", "runtime", "models", "export", "sim", "data", "baselines"},
    "benchmarks": {"base", "graphs", "runtime", "models", "export"},
}
# What the car installs must not need the training stack, nor OpenCV (Pillow it has: the
# dashboard's JPEG previews).
FORBIDDEN_LIBRARIES = {
    "base": {"torch", "onnx", "cv2", "matplotlib", "ncps", "pybullet"},
    "graphs": {"torch", "cv2", "matplotlib", "ncps", "pybullet"},
    "runtime": {"torch", "onnx", "cv2", "matplotlib", "ncps", "pybullet", "tqdm"},
    "sim": {"torch", "ncps"},
}


def layer_of(module: str) -> str | None:
    best, best_length = None, -1
    for layer, prefixes in LAYERS.items():
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best_length:
                best, best_length = layer, len(prefix)
    return best


def imports_of(source: str, module: str) -> set[str]:
    """Every module `source` imports, at any depth, relative imports resolved."""
    found = set()
    package = module.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            found.add(base)
    return found


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def violations(module: str, imported: set[str]) -> list[str]:
    own = layer_of(module)
    problems = []
    for name in sorted(imported):
        target = layer_of(name)
        if target is not None and target != own and target not in MAY_IMPORT[own]:
            problems.append(f"{module} ({own}) imports {name} ({target})")
        if name.split(".")[0] in FORBIDDEN_LIBRARIES.get(own, ()):
            problems.append(f"{module} ({own}) imports {name}")
    return problems


def project_modules():
    for package in ("edge", "runtime", "export", "benchmarks"):
        for path in sorted((ROOT / package).rglob("*.py")):
            yield module_name(path), path


def test_every_module_belongs_to_a_layer():
    assert [module for module, _ in project_modules() if layer_of(module) is None] == []


@pytest.mark.parametrize("layer", list(LAYERS))
def test_each_layer_imports_only_the_layers_below_it(layer):
    problems = []
    for module, path in project_modules():
        if layer_of(module) == layer:
            problems += violations(module, imports_of(path.read_text(), module))
    assert problems == []


def test_the_check_sees_imports_inside_functions_and_relative_ones():
    found = imports_of("def f():\n    from edge.sim import world\n\nimport torch\n", "runtime.cli")
    assert found == {"edge.sim", "torch"}
    assert imports_of("from ..sim import world\n", "edge.analysis.figures") == {"edge.sim"}
    problems = violations("runtime.cli", found)
    assert any("edge.sim (sim)" in problem for problem in problems)
    assert any(problem.endswith("imports torch") for problem in problems)
