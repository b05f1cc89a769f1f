"""The documentation: generated tables match what generates them, and every relative link
points at a file that exists."""

from __future__ import annotations

import re
from pathlib import Path

from tools import refresh_docs

ROOT = Path(__file__).resolve().parent.parent

LINK = re.compile(r"\]\(([^)#\s]+)(#[^)]*)?\)")


def test_generated_blocks_are_up_to_date():
    stale = [item for path in refresh_docs.documents() for item in refresh_docs.refresh(path)[1]]
    assert stale == [], "run: python -m tools.refresh_docs"


def test_relative_links_point_at_files_that_exist():
    missing = []
    for path in refresh_docs.documents():
        for target, _ in LINK.findall(path.read_text()):
            if "://" in target:
                continue
            if not (path.parent / target).exists():
                missing.append(f"{path.relative_to(ROOT)} → {target}")
    assert missing == []


# A speed figure: "4.7 ms", "3.8×" (not a resolution such as 848×480).
SPEED_FIGURE = re.compile(r"\d+(?:\.\d+)? ?ms\b|\d+(?:\.\d+)?×(?!\d)")


def test_readme_and_the_benchmark_manual_type_no_speed_figure_outside_generated_blocks():
    """Figures drift when typed by hand: in README and docs/benchmarks.md every latency and
    speed-up comes from a results file through a generated block."""
    typed = []
    for path in (ROOT / "README.md", ROOT / "docs" / "benchmarks.md"):
        prose = refresh_docs.BLOCK.sub("", path.read_text())
        typed += [f"{path.name}: {line.strip()}" for line in prose.splitlines() if SPEED_FIGURE.search(line)]
    assert typed == []
