"""`python -m edge.analysis`: attention maps, their noise robustness, steering smoothness.

    python -m edge.analysis attention RUN/best.pt --frames SOURCE --out DIR [--count 32] [--mp4]
    python -m edge.analysis noise RUN/best.pt [MORE.pt …] --frames SOURCE --out DIR
    python -m edge.analysis smoothness RECORDING… [--posthoc M.onnx] --out smoothness.png
    python -m edge.analysis closed-loop [RUN/best.pt …] [--sweep SWEEP] [--lidar L.onnx] --out DIR [--laps 5]
    python -m edge.analysis overhead VIDEO --calibration points.json --out DIR [--track test-hall]

SOURCE: a dataset (edge-data build), an episode directory (edge-run --record, the simulator's
generate) or a RealSense recording (.bag/.db3). RECORDING: a telemetry file (edge-run
--telemetry) or an episode directory; with --posthoc, the model also runs on every frame of
each episode, to compare real-time commands (with drops) with post-hoc inference.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from edge.preprocess import FrameSpec, downscale_depth, downscale_rgb, model_input


class AnalysisError(Exception):
    pass


def load_frames(source: Path, spec: FrameSpec, count: int, every: int) -> tuple[np.ndarray, torch.Tensor]:
    """Up to `count` frames, every `every`-th, as (display RGB uint8 [N, h, w, 3], model input
    [N, C, h, w]) at the model's resolution."""
    rgb_small, depth_small, units = [], [], spec.depth_units_m
    if (source / "manifest.json").is_file():
        from edge.data.loader import read_manifest

        manifest = read_manifest(source)
        units = manifest["recordings"][0]["frame_spec"]["depth_units_m"]
        for shard in manifest["shards"]:
            with np.load(source / shard["file"]) as data:
                rgb_small.extend(data["rgb"][::every])
                depth_small.extend(
                    data["depth"][::every] if "depth" in data else [None] * len(data["rgb"][::every])
                )
            if len(rgb_small) >= count:
                break
    else:
        for rgb, depth in _raw_frames(source, every, count):
            if rgb.shape[:2] != (spec.raw_height, spec.raw_width):
                raise AnalysisError(
                    f"{source}: frames are {rgb.shape[1]}×{rgb.shape[0]}, the model was trained on "
                    f"{spec.raw_width}×{spec.raw_height}"
                )
            rgb_small.append(downscale_rgb(rgb, spec.downscale))
            depth_small.append(None if depth is None else downscale_depth(depth, spec.downscale))
    if not rgb_small:
        raise AnalysisError(f"{source}: no frames")
    rgb_small, depth_small = rgb_small[:count], depth_small[:count]
    if rgb_small[0].shape[:2] != (spec.model_height, spec.model_width):
        raise AnalysisError(
            f"{source}: frames are {rgb_small[0].shape[1]}×{rgb_small[0].shape[0]}, the model takes "
            f"{spec.model_width}×{spec.model_height}"
        )
    inputs = [model_input(r, d, units) for r, d in zip(rgb_small, depth_small, strict=True)]
    return np.stack(rgb_small), torch.from_numpy(np.stack(inputs))


def _raw_frames(source: Path, every: int, count: int):
    if (source / "episode.json").is_file():
        from edge.episodes import iter_chunks

        index = 0
        for chunk in iter_chunks(source):
            for row in range(len(chunk["rgb"])):
                if index % every == 0:
                    yield chunk["rgb"][row], chunk["depth"][row] if "depth" in chunk else None
                    count -= 1
                    if count == 0:
                        return
                index += 1
        return
    if source.suffix in (".bag", ".db3"):
        from runtime.errors import SourceEnded
        from runtime.realsense import RecordingSource

        with RecordingSource(source) as recording:
            index = 0
            while count > 0:
                try:
                    frameset = recording.read(1.0)
                except SourceEnded:
                    return
                if index % every == 0:
                    yield frameset.rgb, frameset.depth
                    count -= 1
                index += 1
        return
    raise AnalysisError(f"{source}: not a dataset, an episode or a RealSense recording")


def overlay(rgb: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The mask as a heat map over the frame (RGB uint8)."""
    import cv2

    heat = cv2.applyColorMap((255 * mask).astype(np.uint8), cv2.COLORMAP_JET)[..., ::-1]
    return (0.5 * rgb + 0.5 * heat).astype(np.uint8)


def _depth_view(depth_m: np.ndarray) -> np.ndarray:
    gray = (255 * np.clip(depth_m / 5.0, 0, 1)).astype(np.uint8)
    return np.repeat(gray[..., None], 3, axis=2)


def _load_model(path: Path):
    from edge.models.checkpoint import CheckpointError, load_checkpoint

    try:
        checkpoint = load_checkpoint(path)
    except CheckpointError as error:
        raise AnalysisError(str(error)) from None
    spec = checkpoint.facts.get("frame_spec")
    config = checkpoint.model.config
    spec = (
        FrameSpec.from_dict(spec) if spec else FrameSpec(config.input_width * 4, config.input_height * 4, 4)
    )
    return checkpoint.model.eval(), spec


def attention(args) -> int:
    import cv2

    from edge.analysis.visualbackprop import visual_backprop

    model, spec = _load_model(args.checkpoint)
    display, frames = load_frames(args.frames, spec, args.count, args.every)
    frames = frames[:, : model.config.in_channels]  # RGB models take no depth
    masks = visual_backprop(model, frames)
    args.out.mkdir(parents=True, exist_ok=True)
    images = []
    for index in range(len(frames)):
        panels = []
        for key, mask in masks.items():
            base = _depth_view(frames[index, 3].numpy()) if key == "depth" else display[index]
            panels.append(overlay(base, mask[index].numpy()))
        image = np.concatenate([display[index]] + panels, axis=1)
        cv2.imwrite(str(args.out / f"attention-{index:04d}.png"), image[..., ::-1])
        images.append(image)
    if args.mp4:
        height, width = images[0].shape[:2]
        writer = cv2.VideoWriter(
            str(args.out / "attention.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 10, (width, height)
        )
        for image in images:
            writer.write(image[..., ::-1])
        writer.release()
    print(f"{len(images)} attention images ({', '.join(masks)}) in {args.out}")
    return 0


def noise(args) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from edge.analysis.robustness import PAPER_VARIANCES, attention_ssim

    rows = {}
    for path in args.checkpoints:
        model, spec = _load_model(path)
        _, frames = load_frames(args.frames, spec, args.count, args.every)
        frames = frames[:, : model.config.in_channels]  # RGB models take no depth
        scores = attention_ssim(model, frames, PAPER_VARIANCES)
        name = model.config.architecture
        rows[name] = {
            str(v): {key: float(np.mean(values)) for key, values in maps.items()}
            for v, maps in scores.items()
        }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "noise.json").write_text(json.dumps(rows, indent=2))
    lines = ["| model | map | SSIM @0.1 | @0.2 | @0.3 |", "|---|---|---|---|---|"]
    lines.append("| paper EARLY-LSTM (real car) | frame | 0.86 | 0.75 | 0.67 |")
    figure, axis = plt.subplots(figsize=(6, 4))
    for name, by_variance in rows.items():
        for key in by_variance[str(PAPER_VARIANCES[0])]:
            values = [by_variance[str(v)][key] for v in PAPER_VARIANCES]
            lines.append(f"| {name.upper()} | {key} | " + " | ".join(f"{v:.2f}" for v in values) + " |")
            axis.plot(PAPER_VARIANCES, values, marker="o", label=f"{name} ({key})")
    axis.plot(PAPER_VARIANCES, [0.86, 0.75, 0.67], "k--", label="paper EARLY-LSTM")
    axis.set_xlabel("Gaussian noise variance on RGB")
    axis.set_ylabel("SSIM of attention (noisy vs clean)")
    axis.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(args.out / "noise.png", dpi=120)
    plt.close(figure)
    table = "\n".join(lines) + "\n"
    (args.out / "noise.md").write_text(table)
    print(table)
    return 0


def smoothness(args) -> int:
    from edge.analysis.smoothness import plot_histograms, steering_changes, summary

    series = {}
    for path in args.recordings:
        if (path / "episode.json").is_file():
            from edge.episodes import iter_chunks

            chunks = list(iter_chunks(path))
            series[f"{path.name} (recorded)"] = np.concatenate([c["steering_rad"] for c in chunks])
            if args.posthoc:
                series[f"{path.name} ({args.posthoc.name}, every frame)"] = _posthoc(args.posthoc, chunks)
        elif path.with_name(path.name + ".json").is_file():
            from runtime.telemetry import read_telemetry

            rows = read_telemetry(path)
            series[f"{path.name} (real time, {int(rows['drops'].sum())} drops)"] = rows["steering_rad"]
        else:
            raise AnalysisError(f"{path}: not an episode directory or a telemetry file")
    plot_histograms(series, args.out)
    for label, values in series.items():
        facts = summary(steering_changes(values))
        print(
            f"{label}: {facts['commands']} commands, mean |Δ| {facts['mean_rad']:.4f} rad, "
            f"p95 {facts['p95_rad']:.4f}, max {facts['max_rad']:.4f}"
        )
    print(f"wrote {args.out}")
    return 0


def closed_loop(args) -> int:
    from edge.analysis.experiments import CONDITIONS, run_study, sweep_checkpoints

    checkpoints = list(args.checkpoints)
    if args.sweep:
        if not (args.sweep / "open-loop.json").is_file():
            raise AnalysisError(f"{args.sweep}: no open-loop.json; run edge-sweep first")
        checkpoints += sweep_checkpoints(args.sweep)
    if not checkpoints:
        raise AnalysisError("give checkpoints or --sweep")
    for path in checkpoints + ([args.lidar] if args.lidar else []):
        if not path.is_file():
            raise AnalysisError(f"{path}: no such file")
    conditions = CONDITIONS
    if args.conditions:
        known = {c[0]: c for c in CONDITIONS}
        unknown = [c for c in args.conditions if c not in known]
        if unknown:
            raise AnalysisError(f"unknown conditions {unknown}; choose from {list(known)}")
        conditions = tuple(known[c] for c in args.conditions)
    report = run_study(checkpoints, args.out, args.laps, args.duty, args.lidar, conditions)
    print(f"wrote {report}")
    return 0


def overhead(args) -> int:
    from edge.analysis import overhead as tracking

    try:
        homography = tracking.read_calibration(args.calibration)
        pixels = tracking.track_pixels(args.video)
        first = next(tracking.read_frames(args.video))
    except tracking.TrackingError as error:
        raise AnalysisError(str(error)) from None
    world = tracking.to_world(pixels, homography)
    args.out.mkdir(parents=True, exist_ok=True)
    rows = ["frame,u_px,v_px,x_m,y_m"] + [
        f"{i},{u:.2f},{v:.2f},{x:.4f},{y:.4f}"
        for i, ((u, v), (x, y)) in enumerate(zip(pixels, world, strict=True))
    ]
    (args.out / "path.csv").write_text("\n".join(rows) + "\n")
    tracking.plot_path(first, pixels, args.out / "path-over-video.png")
    found = int(np.isfinite(pixels).all(axis=1).sum())
    if args.track:
        from edge.sim.devices import SimReport
        from edge.sim.track import Track

        track = Track.load(args.track)
        report = SimReport(f"{args.track} (overhead video)")
        report.trajectory = [tuple(point) for point in world if np.isfinite(point).all()]
        report.frames = found
        report.plot(track, args.out / "path-over-track.png")
    print(f"car found in {found} of {len(pixels)} frames; path in {args.out / 'path.csv'}")
    return 0


def _posthoc(model_path: Path, chunks: list[dict]) -> np.ndarray:
    from runtime.frames import Frameset
    from runtime.policy import OnnxPolicy

    policy = OnnxPolicy(model_path)
    steering = []
    for chunk in chunks:
        for row in range(len(chunk["rgb"])):
            depth = chunk["depth"][row] if "depth" in chunk else None
            steering.append(
                policy.step(
                    Frameset.of(chunk["rgb"][row].copy(), None if depth is None else depth.copy(), row, 0.0)
                )
            )
    return np.array(steering)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m edge.analysis", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    for name in ("attention", "noise"):
        command = commands.add_parser(name)
        if name == "attention":
            command.add_argument("checkpoint", type=Path)
            command.add_argument("--mp4", action="store_true", help="also write attention.mp4")
        else:
            command.add_argument("checkpoints", type=Path, nargs="+")
        command.add_argument("--frames", type=Path, required=True)
        command.add_argument("--out", type=Path, required=True)
        command.add_argument("--count", type=int, default=32)
        command.add_argument("--every", type=int, default=10, help="take every N-th frame")
    command = commands.add_parser("smoothness")
    command.add_argument("recordings", type=Path, nargs="+")
    command.add_argument("--posthoc", type=Path, help="an ONNX model to run on every frame of each episode")
    command.add_argument("--out", type=Path, required=True)
    command = commands.add_parser("closed-loop", help="the paper's closed-loop study in the simulator")
    command.add_argument("checkpoints", type=Path, nargs="*")
    command.add_argument("--sweep", type=Path, help="pick models from this sweep by the double grouping")
    command.add_argument("--lidar", type=Path, help="an exported TinyLidarNet to drive beside them")
    command.add_argument("--out", type=Path, required=True)
    command.add_argument("--laps", type=float, default=5.0)
    command.add_argument("--duty", type=float, default=0.09, help="the speed the models were trained at")
    command.add_argument("--conditions", nargs="+", help="a subset, e.g. clean 'noise 0.1'")
    command = commands.add_parser("overhead", help="the car's path from an overhead camera video")
    command.add_argument("video", type=Path)
    command.add_argument("--calibration", type=Path, required=True, help="JSON: pixels ↔ world_m points")
    command.add_argument("--out", type=Path, required=True)
    command.add_argument("--track", help="also draw the path over this track's map")
    args = parser.parse_args(argv)
    commands_by_name = {
        "attention": attention,
        "noise": noise,
        "smoothness": smoothness,
        "closed-loop": closed_loop,
        "overhead": overhead,
    }
    try:
        return commands_by_name[args.command](args)
    except AnalysisError as error:
        print(f"edge.analysis: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
