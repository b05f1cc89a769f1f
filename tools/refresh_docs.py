"""Regenerates what the documentation shows from a run or from the code, so no table is kept by
hand: every block between

    <!-- generated: file results/analysis/sweep/open-loop.md -->
    …
    <!-- end generated -->

in README.md and docs/*.md is replaced by the named file's contents (`file PATH`, relative to
the repository root) or by a command's output (`command python -m edge.models`, run with this
Python from the repository root).

    python -m tools.refresh_docs           # rewrite the blocks
    python -m tools.refresh_docs --check   # exit 1 and name the stale blocks (the tests do)
"""

from __future__ import annotations

import argparse
import re
import shlex
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BLOCK = re.compile(r"(<!-- generated: (file|command) (.+?) -->\n)(.*?)(<!-- end generated -->)", re.DOTALL)


def documents() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def generate(kind: str, argument: str) -> str:
    if kind == "file":
        text = (ROOT / argument).read_text()
    else:
        command = shlex.split(argument)
        if command[0] == "python":
            command[0] = sys.executable
        text = subprocess.run(command, cwd=ROOT, check=True, capture_output=True, text=True).stdout
    return text if text.endswith("\n") else text + "\n"


def refresh(path: Path) -> tuple[str, list[str]]:
    """The document with its blocks regenerated, and the blocks that were stale."""
    stale = []

    def replace(match: re.Match) -> str:
        opening, kind, argument, old, closing = match.groups()
        new = generate(kind, argument)
        if new != old:
            stale.append(f"{path.relative_to(ROOT)}: {kind} {argument}")
        return opening + new + closing

    return BLOCK.sub(replace, path.read_text()), stale


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="change nothing; exit 1 if a block is stale")
    args = parser.parse_args(argv)
    all_stale = []
    for path in documents():
        text, stale = refresh(path)
        all_stale += stale
        if stale and not args.check:
            path.write_text(text)
    for item in all_stale:
        print(("stale: " if args.check else "refreshed: ") + item)
    return 1 if args.check and all_stale else 0


if __name__ == "__main__":
    raise SystemExit(main())
