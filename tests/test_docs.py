"""The documentation: generated tables match what generates them, and every relative link
points at a file that exists."""

from __future__ import annotations

import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "scripts"))

import refresh_docs  # noqa: E402

LINK = re.compile(r"\]\(([^)#\s]+)(#[^)]*)?\)")


def test_generated_blocks_are_up_to_date():
    stale = [item for path in refresh_docs.documents() for item in refresh_docs.refresh(path)[1]]
    assert stale == [], "run: python scripts/refresh_docs.py"


def test_relative_links_point_at_files_that_exist():
    missing = []
    for path in refresh_docs.documents():
        for target, _ in LINK.findall(path.read_text()):
            if "://" in target:
                continue
            if not (path.parent / target).exists():
                missing.append(f"{path.relative_to(ROOT)} → {target}")
    assert missing == []
