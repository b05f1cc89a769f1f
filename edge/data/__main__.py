"""`python -m edge.data build EPISODE… --out DIR [--downscale 4]`: episodes → dataset shards.

An argument that is a directory of episodes (e.g. the `--record` directory) stands for every
episode in it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from edge.data.build import DatasetError, build_dataset


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m edge.data", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    build = commands.add_parser("build", help="episodes → downscaled, labelled shards + manifest")
    build.add_argument("episodes", nargs="+", type=Path)
    build.add_argument("--out", type=Path, required=True)
    build.add_argument("--downscale", type=int, default=4)
    args = parser.parse_args(argv)
    episodes = []
    for path in args.episodes:
        if (path / "episode.json").is_file():
            episodes.append(path)
        elif path.is_dir():
            episodes.extend(sorted(p.parent for p in path.glob("*/episode.json")))
        else:
            print(f"edge.data: error: {path}: not an episode or a directory of episodes", file=sys.stderr)
            return 2
    if not episodes:
        print("edge.data: error: no episodes found", file=sys.stderr)
        return 2
    try:
        report = build_dataset(episodes, args.out, args.downscale)
    except (DatasetError, ValueError) as error:
        print(f"edge.data: error: {error}", file=sys.stderr)
        return 1
    print(f"{report.recordings} recordings, {report.frames} frames, {report.shards} shards in {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
