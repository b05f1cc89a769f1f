"""int8 beside fp32, model by model: `python -m benchmarks.int8 MODEL.onnx ... [--calibration
EPISODE ...] [--held-out EPISODE ...]`.

Quantizes each model as `edge-export --int8` does (into a scratch directory), then prints, in
one run and taking turns: the step latency of both files (p50, p99, the car's session
options), and the int8 steering's difference from fp32 on the calibration frames and on the
held-out drives (driving order, the state carried). Without --calibration, synthetic frames
calibrate (figures for latency only: an untrained or synthetic-calibrated model's error says
nothing about a trained one's).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

from benchmarks.bench import int8_variant
from edge.metadata import read_metadata
from edge.preprocess import frame_feeds
from edge.synthetic_frames import synthetic_frames
from export.quantize import CALIBRATION_FRAMES, load_calibration, quantize_model, run_sequence
from runtime.inference import session_options


def step_times(sessions: dict[str, ort.InferenceSession], feeds: dict, steps: int) -> dict[str, np.ndarray]:
    times = {name: [] for name in sessions}
    for _ in range(4):  # turns, so that a slow spell falls on all alike
        for name, session in sessions.items():
            for _ in range(10):
                session.run(None, feeds)
            for _ in range(steps // 4):
                start = time.perf_counter()
                session.run(None, feeds)
                times[name].append(1e3 * (time.perf_counter() - start))
    return {name: np.array(values) for name, values in times.items()}


def steering_error(fp32: ort.InferenceSession, int8: ort.InferenceSession, meta, sources, frames: int) -> str:
    errors = []
    for source in sources:
        sequence = load_calibration(source, meta, frames)
        errors.append(np.abs(run_sequence(int8, meta, sequence)[0] - run_sequence(fp32, meta, sequence)[0]))
    error = np.concatenate(errors)
    return f"{error.max():.1e} / {error.mean():.1e}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser("python -m benchmarks.int8", description=__doc__.splitlines()[0])
    parser.add_argument("models", type=Path, nargs="+")
    parser.add_argument("--calibration", nargs="*", default=[], help="episodes or .npz files (edge-export's)")
    parser.add_argument("--held-out", nargs="*", default=[], help="episodes to measure the steering error on")
    parser.add_argument("--frames", type=int, default=CALIBRATION_FRAMES, help="frames of each source")
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    print(
        f"onnxruntime {ort.__version__}, {args.threads} threads; step latency in ms, p50 / p99; "
        "int8 steering − fp32 in rad, max / mean"
    )
    print("| model | fp32 | int8 | int8 ÷ fp32 (p50) | Δ steering, calibration | Δ steering, held out |")
    print("|---|---:|---:|---:|---:|---:|")
    with tempfile.TemporaryDirectory() as scratch:
        for model in args.models:
            meta = read_metadata(model)
            int8_path = Path(scratch) / f"{model.stem}.int8.onnx"
            if args.calibration:
                report = quantize_model(model, int8_path, args.calibration, args.frames)
            else:
                _, report = int8_variant(model, 16, int8_path)
            sessions = {
                name: ort.InferenceSession(
                    str(path), session_options(args.threads), providers=["CPUExecutionProvider"]
                )
                for name, path in (("fp32", model), ("int8", int8_path))
            }
            rgb, depth = next(iter(synthetic_frames(meta.frame, 1, seed=7)))
            feeds = {
                **frame_feeds(rgb, depth if meta.uses_depth else None),
                **{s.input: np.zeros(s.shape, np.float32) for s in meta.state},
            }
            times = step_times(sessions, feeds, args.steps)
            p50 = {name: np.percentile(t, 50) for name, t in times.items()}
            latency = {name: f"{p50[name]:.2f} / {np.percentile(t, 99):.2f}" for name, t in times.items()}
            held_out = (
                steering_error(sessions["fp32"], sessions["int8"], meta, args.held_out, args.frames * 4)
                if args.held_out
                else "—"
            )
            print(
                f"| {model.stem} | {latency['fp32']} | {latency['int8']} | {p50['int8'] / p50['fp32']:.2f} "
                f"| {report.steering_max_abs_error_rad:.1e} / {report.steering_mean_abs_error_rad:.1e} "
                f"| {held_out} |",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
