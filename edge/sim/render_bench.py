"""The simulator's two cameras side by side: `python -m edge.sim.render_bench`.

Renders the same poses of a shipped track (the hall as the study drives it) with pybullet's
TinyRenderer and with the GL camera, in turns, and prints ms per frame and the ratio, with the
CPU class, twice: the renderer alone (RGB, depth and body ids read back) and `World.render`, what
the closed loop and the data generation call per frame (the depth camera's model, about 2 ms of
numpy, applied to either renderer's image).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from edge.sim.camera_model import CameraModel
from edge.sim.car import CarState
from edge.sim.track import Track
from edge.sim.world import World
from runtime.versions import cpu


def poses(track: Track, count: int) -> list[CarState]:
    indices = np.linspace(0, len(track.centreline) - 1, count, endpoint=False).astype(int)
    return [
        CarState(*track.centreline[i], float(np.arctan2(track.tangent[i][1], track.tangent[i][0])))
        for i in indices
    ]


def raw(world: World):
    """The renderer's own image of a pose, as World.render asks for it (no depth model)."""

    def render(state: CarState):
        return world._draw(*world.view(state), world._projection)

    return render


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m edge.sim.render_bench", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--track", default="test-hall")
    parser.add_argument("--size", default="424x240", help="WIDTHxHEIGHT (the bundled models' camera)")
    parser.add_argument("--frames", type=int, default=40, help="frames per renderer per round")
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args(argv)
    width, height = (int(v) for v in args.size.split("x"))
    track = Track.load(args.track)
    camera = CameraModel(width=width, height=height)
    states = poses(track, args.frames)
    times: dict[tuple[str, str], list[float]] = {}
    with World(track, camera, renderer="tiny") as tiny, World(track, camera, renderer="gl") as gl:
        if gl.renderer != "gl":
            raise SystemExit("the GL camera is not available here (see the line above)")
        for world in (tiny, gl):
            world.render(states[0])  # the first frame uploads the scene
        for _ in range(args.rounds):
            for world in (tiny, gl):
                for what, call in (("renderer alone", raw(world)), ("World.render", world.render)):
                    for state in states:
                        started = time.perf_counter()
                        call(state)
                        times.setdefault((what, world.renderer), []).append(
                            (time.perf_counter() - started) * 1e3
                        )
        triangles = len(gl.scene.geometry.array()) // 3
    here = cpu()
    p50 = {key: float(np.median(values)) for key, values in times.items()}
    print(
        f"{args.track} at {width}x{height}, {triangles} triangles, on {here['model']} ({here['cpu_class']})"
    )
    print("| what is timed | TinyRenderer ms p50 | GL ms p50 | GL faster by |\n|---|---:|---:|---:|")
    for what in ("renderer alone", "World.render"):
        tiny_ms, gl_ms = p50[(what, "tiny")], p50[(what, "gl")]
        print(f"| {what} | {tiny_ms:.1f} | {gl_ms:.1f} | {tiny_ms / gl_ms:.1f}x |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
