"""The house's limits on the code the car runs, on training, on the simulator and on the
benchmarks: no function over 60 lines and no class over 200 (docstrings included), so that each
does one job and can be read at once."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
FUNCTION_LINES, CLASS_LINES = 60, 200


def oversized(source: str, where: str) -> list[str]:
    found = []
    for node in ast.walk(ast.parse(source)):
        limit = CLASS_LINES if isinstance(node, ast.ClassDef) else FUNCTION_LINES
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            lines = node.end_lineno - node.lineno + 1
            if lines > limit:
                found.append(f"{where}: {node.name} is {lines} lines (at most {limit})")
    return found


ROOMS = ("runtime", "edge/train", "edge/sim", "benchmarks")


def test_no_function_or_class_in_the_limited_rooms_outgrows_the_limits():
    paths = sorted(path for room in ROOMS for path in (ROOT / room).rglob("*.py"))
    assert len(paths) > 50
    found = [line for path in paths for line in oversized(path.read_text(), str(path.relative_to(ROOT)))]
    assert found == []


def test_the_limits_are_measured_from_the_first_line_to_the_last():
    long_function = "def f():\n" + "    x = 1\n" * 60
    assert oversized(long_function, "m.py") == ["m.py: f is 61 lines (at most 60)"]
    assert oversized("class C:\n" + "    x = 1\n" * 199, "m.py") == []
