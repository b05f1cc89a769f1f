"""`python -m edge.sim`: list the tracks, or generate expert episodes for training.

    python -m edge.sim tracks
    python -m edge.sim generate --out data/sim --laps 1 [--tracks oval kidney …] [--width 424 --height 240]
        [--randomize] [--layouts N] [--depth-unaligned]
    python -m edge.sim layout SEED --out my-layout.json

Closed-loop driving of a model is `edge-run --model M.onnx --sim TRACK --laps 2 --plot run.png`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from edge.sim.camera_model import CameraModel
from edge.sim.track import Track, available

TRAINING = ["oval", "kidney", "hairpin", "chicane", "technical"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m edge.sim", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    commands.add_parser("tracks", help="list the shipped tracks")
    generate = commands.add_parser("generate", help="expert drives → episodes")
    generate.add_argument("--out", type=Path, required=True)
    generate.add_argument(
        "--tracks", nargs="*", default=TRAINING, help="shipped layouts (none: only --layouts)"
    )
    generate.add_argument("--laps", type=float, default=1.0)
    generate.add_argument("--width", type=int, default=424)
    generate.add_argument("--height", type=int, default=240)
    generate.add_argument("--seed", type=int, default=0)
    generate.add_argument(
        "--randomize", action="store_true", help="a random hall and camera jitter for every drive"
    )
    generate.add_argument("--layouts", type=int, default=0, help="also drive N procedural layouts")
    generate.add_argument(
        "--depth-unaligned", action="store_true",
        help="record the depth camera's own frames (and its calibration) instead of depth aligned to "
        "color, for `edge-data build --depth-align-at model`",
    )  # fmt: skip
    layout = commands.add_parser("layout", help="a procedural layout as a track file")
    layout.add_argument("seed", type=int)
    layout.add_argument("--out", type=Path, required=True)
    layout.add_argument("--hall", default="paper", help="the hall preset it is drawn in")
    args = parser.parse_args(argv)
    if args.command == "tracks":
        for name in available():
            track = Track.load(name)
            description = track.extras.get("description", "")
            print(f"{name:<12} {track.length_m:5.1f} m, {track.width_m:.1f} m wide  {description}")
        return 0
    if args.command == "layout":
        from edge.sim.layouts import LayoutError, write_layout

        try:
            print(write_layout(args.seed, args.out, args.hall))
        except LayoutError as error:
            print(f"python -m edge.sim layout: {error}; try another seed")
            return 2
        return 0
    from edge.sim.generate import generate as run_generate

    camera = CameraModel(width=args.width, height=args.height, depth_aligned=not args.depth_unaligned)
    episodes = run_generate(
        args.tracks, args.out, camera, args.laps, args.seed, randomize=args.randomize, layouts=args.layouts
    )
    for episode in episodes:
        print(episode)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
