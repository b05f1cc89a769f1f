"""`python -m edge.analysis`: attention maps, their noise robustness, steering smoothness.

    python -m edge.analysis attention RUN/best.pt --frames SOURCE --out DIR [--count 32] [--mp4]
    python -m edge.analysis noise RUN/best.pt [MORE.pt …] --frames SOURCE --out DIR
    python -m edge.analysis smoothness RECORDING… [--posthoc M.onnx] --out smoothness.png
    python -m edge.analysis closed-loop [RUN/best.pt | MODEL.onnx …] [--sweep SWEEP] [--lidar L.onnx]
        --out DIR [--laps 5]
    python -m edge.analysis validate RUN/best.pt OTHER/best.pt … --out DIR [--laps 1]
    python -m edge.analysis overhead VIDEO --calibration points.json --out DIR [--track test-hall]
    python -m edge.analysis state RUN/best.pt [MORE.pt …] --dataset DATASET [--out drift.md]
    python -m edge.analysis alignment --camera-sweep S --model-sweep S --study study.json --out F.md
    python -m edge.analysis alignment --camera-run PT STUDY --model-run PT STUDY --out F.md

SOURCE: a dataset (edge-data build), an episode directory (edge-run --record, the simulator's
generate) or a RealSense recording (.bag/.db3). RECORDING: a telemetry file (edge-run
--telemetry) or an episode directory; with --posthoc, the model also runs on every frame of
each episode, to compare real-time commands (with drops) with post-hoc inference.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from edge.analysis.inputs import AnalysisError, load_frames, load_model
from edge.sim.expert import TRAINING_DUTY


def attention(args) -> int:
    from edge.analysis.figures import write_attention
    from edge.analysis.visualbackprop import visual_backprop

    model, spec = load_model(args.checkpoint)
    display, frames = load_frames(args.frames, spec, args.count, args.every)
    frames = frames[:, : model.config.in_channels]  # RGB models take no depth
    masks = visual_backprop(model, frames)
    count = write_attention(display, frames, masks, args.out, args.mp4)
    print(f"{count} attention images ({', '.join(masks)}) in {args.out}")
    return 0


def noise(args) -> int:
    from edge.analysis.figures import write_noise_report
    from edge.analysis.robustness import PAPER_VARIANCES, attention_ssim

    rows = {}
    for path in args.checkpoints:
        model, spec = load_model(path)
        _, frames = load_frames(args.frames, spec, args.count, args.every)
        frames = frames[:, : model.config.in_channels]  # RGB models take no depth
        scores = attention_ssim(model, frames, PAPER_VARIANCES)
        rows[model.config.architecture] = {
            str(v): {key: float(np.mean(values)) for key, values in maps.items()}
            for v, maps in scores.items()
        }
    print(write_noise_report(rows, PAPER_VARIANCES, args.out))
    return 0


def smoothness(args) -> int:
    from edge.analysis.smoothness import plot_histograms, posthoc_steering, steering_changes, summary

    series = {}
    for path in args.recordings:
        if (path / "episode.json").is_file():
            from edge.episodes import iter_chunks

            chunks = list(iter_chunks(path))
            series[f"{path.name} (recorded)"] = np.concatenate([c["steering_rad"] for c in chunks])
            if args.posthoc:
                series[f"{path.name} ({args.posthoc.name}, every frame)"] = posthoc_steering(
                    args.posthoc, chunks
                )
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


def noise_to_failure(args) -> int:
    from edge.analysis.noise_failure import noise_to_failure as run

    for path in args.checkpoints:
        if not path.is_file():
            raise AnalysisError(f"{path}: no such file")
    for name, found in run(list(args.checkpoints), args.out, args.laps).items():
        print(f"{name}: fails at {found['clipped']} clipped, {found['unclipped']} unclipped (None: never)")
    print(f"wrote {args.out / 'noise-to-failure.png'}")
    return 0


def closed_loop(args) -> int:
    from edge.analysis.conditions import CONDITIONS, DROPS_CURVE, declared_ood, delays, on_unseen_layouts
    from edge.analysis.study import StudyError, run_study, sweep_checkpoints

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
    for path in args.int8 or []:
        if not path.exists():
            raise AnalysisError(f"--int8 {path}: no such episode or .npz file")
    conditions = CONDITIONS + (DROPS_CURVE if args.drops_curve else ())
    if args.on_unseen_layouts:
        conditions += tuple(c for c in on_unseen_layouts(conditions) if c not in conditions)
    conditions += (delays() if args.delays else ()) + (declared_ood() if args.declared_ood else ())
    if args.conditions:  # a subset of any of them, the delays and the declared family included
        everything = CONDITIONS + DROPS_CURVE
        everything += on_unseen_layouts(everything) + delays() + declared_ood()
        known = {c[0]: c for c in everything}
        unknown = [c for c in args.conditions if c not in known]
        if unknown:
            raise AnalysisError(f"unknown conditions {unknown}; choose from {list(known)}")
        conditions = tuple(known[c] for c in args.conditions)
    try:
        report = run_study(
            checkpoints, args.out, args.laps, args.duty, args.lidar, conditions, args.ray, args.int8
        )
    except StudyError as error:
        raise AnalysisError(str(error)) from None
    print(f"wrote {report}")
    return 0


def alignment(args) -> int:
    from edge.analysis.alignment import compare, compare_runs

    sweeps, runs = (args.camera_sweep, args.model_sweep, args.study), (args.camera_run, args.model_run)
    if all(sweeps) and not any(runs):
        for sweep in sweeps[:2]:
            if not (sweep / "open-loop.json").is_file():
                raise AnalysisError(f"{sweep}: no open-loop.json; run edge-sweep first")
        text = compare(args.camera_sweep, args.model_sweep, args.study, args.arch)
    elif all(runs) and not any(sweeps):
        for run in runs:
            for path in run:
                if not path.is_file():
                    raise AnalysisError(
                        f"{path}: no such file (give a best.pt and the study.json of its drives)"
                    )
        text = compare_runs(tuple(args.camera_run), tuple(args.model_run))
    else:
        raise AnalysisError(
            "give --camera-sweep, --model-sweep and --study, or --camera-run and --model-run (not both ways)"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(f"wrote {args.out}")
    return 0


def validate(args) -> int:
    from edge.analysis.validation import validate as drive_validation

    for checkpoint in args.checkpoints:
        if not checkpoint.is_file():
            raise AnalysisError(f"{checkpoint}: no such checkpoint")
    winner = drive_validation(args.checkpoints, args.out, args.laps)
    print((args.out / "validation.md").read_text(), end="")
    print(f"chosen: {winner}")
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
        from edge.sim.simulation import SimReport
        from edge.sim.track import Track

        track = Track.load(args.track)
        report = SimReport(f"{args.track} (overhead video)")
        report.trajectory = [tuple(point) for point in world if np.isfinite(point).all()]
        report.frames = found
        report.plot(track, args.out / "path-over-track.png")
    print(f"car found in {found} of {len(pixels)} frames; path in {args.out / 'path.csv'}")
    return 0


def state(args) -> int:
    from edge.analysis.state import WINDOW, drift_table, state_drift
    from edge.models.checkpoint import CheckpointError, load_checkpoint

    rows = {}
    for path in args.checkpoints:
        try:
            checkpoint = load_checkpoint(path)
        except CheckpointError as error:
            raise AnalysisError(str(error)) from None
        test = checkpoint.facts.get("split", {}).get("test")
        if not test:
            raise AnalysisError(f"{path}: names no test recordings (the checkpoints edge-train writes do)")
        model = checkpoint.model.eval()
        window = checkpoint.facts.get("training", {}).get("sequence", WINDOW)
        rows[f"{model.config.architecture} ({path})"] = state_drift(
            model, args.dataset, test, args.length, window=window
        )
    table = drift_table(rows, args.length)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(table)
    print(table, end="")
    return 0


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
    command.add_argument(
        "checkpoints", type=Path, nargs="*", help="best.pt checkpoints or exported .onnx models"
    )
    command.add_argument("--sweep", type=Path, help="pick models from this sweep by the double grouping")
    command.add_argument("--lidar", type=Path, help="an exported TinyLidarNet to drive beside them")
    command.add_argument("--out", type=Path, required=True)
    command.add_argument("--laps", type=float, default=5.0)
    command.add_argument(
        "--duty",
        type=float,
        help="drive every model at this duty (default: each at its own training duty, as edge-run "
        f"--sim does; TinyLidarNet at the simulator's training speed, {TRAINING_DUTY})",
    )
    command.add_argument("--conditions", nargs="+", help="a subset, e.g. clean 'noise 0.1'")
    command.add_argument("--ray", metavar="ADDRESS", help="drive as Ray tasks (local | auto | host:port)")
    command.add_argument(
        "--drops-curve",
        action="store_true",
        help="also drive at 25, 20, 15, 10 of 30 fps (a curve in the report)",
    )
    command.add_argument(
        "--int8",
        type=Path,
        nargs="+",
        metavar="CALIBRATION",
        help="also drive each model's int8 export, calibrated on these episodes or .npz files",
    )
    command.add_argument(
        "--on-unseen-layouts",
        action="store_true",
        help="the noise and drops conditions also on the 3 unseen layouts (the paper's scale)",
    )
    command.add_argument(
        "--delays",
        action="store_true",
        help="the car's delay: 66 and 100 ms from frame to wheels, on the test and unseen layouts",
    )
    command.add_argument(
        "--declared-ood",
        action="store_true",
        help="the out-of-distribution family declared before training (edge/analysis/ood_family.json)",
    )
    command = commands.add_parser(
        "noise-to-failure",
        help="the paper's input noise past 0.3, clipped and unclipped, until each model fails (test layout)",
    )
    command.add_argument(
        "checkpoints", type=Path, nargs="+", help="best.pt checkpoints or exported .onnx models"
    )
    command.add_argument(
        "--out", type=Path, required=True, help="the study's directory (its drives are reused)"
    )
    command.add_argument("--laps", type=float, default=5.0)
    command = commands.add_parser(
        "alignment",
        help="depth aligned by the camera against aligned at model resolution (two sweeps and a study, "
        "or two trained models and their studies)",
    )
    command.add_argument("--camera-sweep", type=Path, help="the sweep on camera-aligned depth")
    command.add_argument("--model-sweep", type=Path, help="the sweep on depth aligned in the model")
    command.add_argument("--study", type=Path, help="study.json of the camera-sN and model-sN drives")
    for way, depth in (("camera", "camera-aligned depth"), ("model", "depth aligned in the model")):
        command.add_argument(
            f"--{way}-run",
            type=Path,
            nargs=2,
            metavar=("BEST_PT", "STUDY_JSON"),
            help=f"a model trained on {depth} and the study.json of its drives",
        )
    command.add_argument(
        "--arch", default="early-lstm", help="with sweeps: the architecture compared (runs name their own)"
    )
    command.add_argument("--out", type=Path, required=True, help="the markdown file to write")
    command = commands.add_parser("validate", help="choose between trained models on validation layouts")
    command.add_argument("checkpoints", type=Path, nargs="+")
    command.add_argument("--out", type=Path, required=True)
    command.add_argument("--laps", type=float, default=1.0)
    command = commands.add_parser("overhead", help="the car's path from an overhead camera video")
    command.add_argument("video", type=Path)
    command.add_argument("--calibration", type=Path, required=True, help="JSON: pixels ↔ world_m points")
    command.add_argument("--out", type=Path, required=True)
    command.add_argument("--track", help="also draw the path over this track's map")
    command = commands.add_parser(
        "state",
        help="does the model hold its recurrent state over a drive (carried vs zeroed every 16 frames)",
    )
    command.add_argument("checkpoints", type=Path, nargs="+")
    command.add_argument("--dataset", type=Path, required=True, help="the dataset the models were trained on")
    command.add_argument("--length", type=int, default=256, help="frames the state is carried through")
    command.add_argument("--out", type=Path, help="also write the table here (markdown)")
    args = parser.parse_args(argv)
    commands_by_name = {
        "state": state,
        "attention": attention,
        "noise": noise,
        "smoothness": smoothness,
        "closed-loop": closed_loop,
        "noise-to-failure": noise_to_failure,
        "validate": validate,
        "alignment": alignment,
        "overhead": overhead,
    }
    try:
        return commands_by_name[args.command](args)
    except AnalysisError as error:
        print(f"edge.analysis: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
