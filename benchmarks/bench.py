"""`edge-bench`: latency and throughput of the real `edge-run` loop on pinned cores, with
mocked devices (a librealsense software_device for the camera, a drained pseudo-terminal
for the VESC), beside the paper-style pipeline (Pillow + torch eager) and onnxruntime with
default options, measured in the same process.

Writes `results.json` (one record per model × setting), `results.md` (every figure),
`summary.md` (each model's first setting: edge-run's, or `--setting`'s) and `latency.png`.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
import warnings
from pathlib import Path

import numpy as np
import onnxruntime as ort
from tqdm import tqdm

import edge
from benchmarks.measure import loop_record, percentiles, run_loop, steady
from benchmarks.report import markdown, plot, summary
from benchmarks.settings import (
    ALIGNED_IN_MODEL,
    EDGE_RUN,
    ORT_DEFAULTS,
    SETTINGS,
    SPEC,
    Setting,
    spec_of,
    with_dashboard,
)
from edge.camera import nominal_depth_to_color
from edge.errors import EdgeError
from edge.metadata import read_metadata
from edge.models import ARCHITECTURES
from edge.preprocess import FrameSpec, frame_feeds
from edge.synthetic_frames import synthetic_frames
from runtime.config import ModelSettings
from runtime.inference import session_options
from runtime.versions import cpu


def export_models(
    architectures, directory: Path, parity_steps: int, spec: FrameSpec = SPEC
) -> dict[str, Path]:
    """Untrained, seeded models (latency does not depend on the weights), cached on disk."""
    from export.onnx_export import export_untrained

    return {
        architecture: export_untrained(architecture, directory, parity_steps, spec)
        for architecture in tqdm(architectures, desc=f"export ({spec.filter})", unit="model")
    }


class PaperPipeline:
    """The paper's way on the car, as a driver the loop runs like the exported model: Pillow's
    Lanczos resize of the camera's frames to the model's input, then one torch eager step of the
    architecture (seeded weights: latency does not depend on them)."""

    throttle = 1.0
    steering_limits_rad = (-1.0, 1.0)

    def __init__(self, architecture: str, frame: FrameSpec):
        import torch

        from edge.camera import D435I_NOMINAL
        from edge.models import build_model

        torch.manual_seed(0)
        self.model = build_model(architecture, intrinsics=D435I_NOMINAL).eval()
        self.frame, self.uses_depth = frame, self.model.config.uses_depth
        self.name = f"paper-style {architecture}"
        self.reset()

    def check_source(self, info) -> None:
        pass

    def reset(self) -> None:
        self.state = self.model.initial_state(1)

    def step(self, frameset) -> float:
        import torch
        from PIL import Image

        size = (self.frame.model_width, self.frame.model_height)
        with torch.no_grad():
            small = np.asarray(Image.fromarray(frameset.rgb).resize(size, Image.LANCZOS), dtype=np.float32)
            channels = [torch.from_numpy(small / 255.0).permute(2, 0, 1)]
            if self.uses_depth:
                metres = frameset.depth.astype(np.float32) * self.frame.depth_units_m
                small_depth = Image.fromarray(metres, mode="F").resize(size, Image.LANCZOS)
                channels.append(torch.from_numpy(np.asarray(small_depth))[None])
            steering, self.state = self.model.step(torch.cat(channels)[None], self.state)
        return float(steering[0])


def paper_baseline(architecture: str, steps: int, frame: FrameSpec = SPEC) -> list[float]:
    """The paper's way, unthrottled: ms per step of `PaperPipeline` (the first few left out)."""
    from runtime.frames import Frameset

    pipeline = PaperPipeline(architecture, frame)
    frames = [Frameset.of(rgb, depth, 1, 0.0) for rgb, depth in synthetic_frames(frame, 8, seed=4)]
    times = []
    for index in range(steps):
        start = time.perf_counter()
        pipeline.step(frames[index % len(frames)])
        times.append((time.perf_counter() - start) * 1e3)
    return steady(times)


def preprocess_alone(
    uses_depth: bool, steps: int, setting: Setting = EDGE_RUN, base: FrameSpec = SPEC
) -> list[float]:
    """The preprocessing graph by itself (raw frames → the network's frames), with edge-run's
    session options: its share of a step, measured rather than inferred (ms per call)."""
    from edge.preprocess_graph import build_preprocess_graph

    spec = spec_of(setting, base)
    graph = build_preprocess_graph(spec, uses_depth, planar=True).SerializeToString()
    session = ort.InferenceSession(graph, session_options(setting.threads, setting.spinning))
    calibration = nominal_depth_to_color(spec.model_width, spec.model_height, spec.depth_units_m)
    calibration = calibration if uses_depth and spec.aligns_in_graph else None
    frames = [
        frame_feeds(rgb, depth if uses_depth else None, None, calibration)
        for rgb, depth in synthetic_frames(spec, 8, seed=4)
    ]
    times = []
    for index in range(steps):
        start = time.perf_counter()
        session.run(None, frames[index % len(frames)])
        times.append((time.perf_counter() - start) * 1e3)
    return steady(times)


def _matmul_session(op: str, a: np.ndarray, b: np.ndarray, options: ort.SessionOptions):
    """An onnxruntime session of one matmul, `a` fed and `b` a constant."""
    from onnx import TensorProto, helper, numpy_helper

    kind = TensorProto.FLOAT if op == "MatMul" else TensorProto.INT32
    graph = helper.make_graph(
        [helper.make_node(op, ["a", "b"], ["c"])],
        "matmul",
        [helper.make_tensor_value_info("a", helper.np_dtype_to_tensor_dtype(a.dtype), list(a.shape))],
        [helper.make_tensor_value_info("c", kind, [a.shape[0], b.shape[1]])],
        [numpy_helper.from_array(b, "b")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    return ort.InferenceSession(model.SerializeToString(), options)


def machine_peaks(threads: int = ModelSettings.threads) -> dict[str, float]:
    """What this CPU does at best, with the library the models run on: a large float32 and a
    large uint8 × int8 matmul in onnxruntime, and a 64 MB memory copy."""
    size, rng = 1024, np.random.default_rng(0)

    def matmul_rate(op: str, a: np.ndarray, b: np.ndarray) -> float:
        session = _matmul_session(op, a, b, session_options(threads))
        for _ in range(3):
            session.run(None, {"a": a})
        best = min(_seconds(lambda: session.run(None, {"a": a})) for _ in range(10))
        return 2 * size**3 / best / 1e9

    source, target = np.ones(64 << 20, np.uint8), np.empty(64 << 20, np.uint8)
    copy_s = min(_seconds(lambda: np.copyto(target, source)) for _ in range(5))
    return {
        "float32_gflops": matmul_rate("MatMul", *(rng.random((size, size), np.float32) for _ in range(2))),
        "int8_gops": matmul_rate(
            "MatMulInteger",
            rng.integers(0, 255, (size, size), dtype=np.uint8),
            rng.integers(-127, 127, (size, size), dtype=np.int8),
        ),
        "copy_gbps": 2 * source.nbytes / copy_s / 1e9,  # read and write
    }


def constant_job(steps: int, setting: Setting = EDGE_RUN) -> list[float]:
    """One and the same float32 matmul ([128, 1024] × [1024, 1024]: 268 MFLOP, about a step here), timed
    `steps` times with the setting's session options (ms per call): how far this machine alone
    stretches the tail of a job that never changes. Timed in the same turns as the loop, its
    p99 − p50 is the yardstick for a step's: a step's tail can hardly be shorter than that."""
    rng = np.random.default_rng(1)
    a, b = rng.random((128, 1024), np.float32), rng.random((1024, 1024), np.float32)
    session = _matmul_session("MatMul", a, b, session_options(setting.threads, setting.spinning))
    return steady([1e3 * _seconds(lambda: session.run(None, {"a": a})) for _ in range(steps)])


def _seconds(call) -> float:
    start = time.perf_counter()
    call()
    return time.perf_counter() - start


def roofline(record: dict, peaks: dict) -> dict:
    """Achieved rates of a step and the floor its work implies on this machine (ms)."""
    infer_s = record["memory"]["infer_ms"]["p50"] / 1e3
    float_macs = record["macs"] - record["macs_int8"]
    compute_s = 2 * float_macs / (peaks["float32_gflops"] * 1e9) + 2 * record["macs_int8"] / (
        peaks["int8_gops"] * 1e9
    )
    memory_s = record["bytes"] / (peaks["copy_gbps"] * 1e9)
    return {
        "gops": 2 * record["macs"] / infer_s / 1e9,
        "gbps": record["bytes"] / infer_s / 1e9,
        "compute_floor_ms": compute_s * 1e3,
        "memory_floor_ms": memory_s * 1e3,
        "floor_ms": max(compute_s, memory_s) * 1e3,
    }


def int8_variant(model: Path, frames: int, output: Path | None = None):
    """A QDQ int8 copy of `model` (`output`, or beside it) calibrated on synthetic frames of its
    camera; returns its path and the quantizer's report (steering error against fp32)."""
    from export.quantize import quantize_model

    int8 = output or model.with_suffix(".int8.onnx")
    calibration = int8.with_suffix(".calibration.npz")
    pairs = list(synthetic_frames(read_metadata(model).frame, frames, seed=6))
    np.savez(calibration, rgb=np.stack([p[0] for p in pairs]), depth=np.stack([p[1] for p in pairs]))
    return int8, quantize_model(model, int8, calibration)


def bench_model(architecture: str, path: Path, settings: list[tuple], args) -> tuple[list[dict], np.ndarray]:
    """One record per setting, and the first setting's e2e latencies for the plot. The first
    setting (edge-run's unless --setting) is the one measured against both baselines.

    The settings and both baselines take turns, `args.rounds` times, so that a slow spell of
    this shared machine falls on all of them alike and the ratios between them hold; the paced
    runs, which count drops, follow once."""
    base = read_metadata(path).frame
    models, int8_errors = derived_models(architecture, path, settings, args)
    # The preprocessing alone, once per filter and session options the settings use (with the
    # first setting that uses them), in the same turns.
    first: dict[tuple, Setting] = {}
    for setting in settings:
        first.setdefault(_alone(setting, base), setting)
    turns = _turns(architecture, path, models, settings, first, args)
    paced = paced_turns(architecture, models, settings, args)
    records = []
    for setting in settings:
        record = _record(setting, models[setting.name], base, turns["loop"][setting.name], paced)
        if setting.name in int8_errors:
            record["int8_steering_max_abs_error_rad"] = int8_errors[setting.name]
        if first[_alone(setting, base)] is setting:
            record["preprocess"] = {"step_ms": percentiles(turns["preprocess"][_alone(setting, base)])}
        records.append(record)
    records[0]["paper"] = {"step_ms": percentiles(turns["paper"])}
    for fps in (30, 60):  # the paper's way through the same loop, camera and alignment
        records[0]["paper"][f"paced_{fps}"] = loop_record(paced[PAPER, fps])
    records[0]["ort_default"] = {"step_ms": loop_record(turns["default"])["total_ms"]}  # e2e, the same loop
    records[0]["ort_default"]["paced_30"] = loop_record([run_loop(path, args.paced_frames, 30, ORT_DEFAULTS)])
    records[0]["constant_job"] = {"step_ms": percentiles(turns["constant"])}
    return records, np.concatenate([chunk["rows"]["total_ms"] for chunk in turns["loop"][settings[0].name]])


def derived_models(architecture: str, path: Path, settings: list[Setting], args) -> tuple[dict, dict]:
    """The model file each setting runs (`path`, or what the setting derives: another filter or
    depth path, that model untrained; an int8 copy) and the int8 copies' steering error. Derived
    files go into the run's own directory, never beside the file measured (a shipped model's)."""
    base = read_metadata(path).frame
    resolution = f"{base.raw_width}x{base.raw_height}"
    derived = Path(args.out) / "models" / resolution if getattr(args, "out", None) else path.parent
    models, int8_errors = {}, {}
    for setting in settings:
        models[setting.name] = path
        if spec_of(setting, base) != base:
            exported = export_models([architecture], derived, 2, spec_of(setting, base))
            models[setting.name] = exported[architecture]
        if setting.int8:
            derived.mkdir(parents=True, exist_ok=True)
            int8 = derived / f"{models[setting.name].stem}.int8.onnx"
            models[setting.name], report = int8_variant(models[setting.name], 16, int8)
            int8_errors[setting.name] = report.steering_max_abs_error_rad
    return models, int8_errors


def _alone(setting: Setting, base: FrameSpec) -> tuple:
    """What the preprocessing alone depends on in a setting."""
    return spec_of(setting, base), setting.threads, setting.spinning


def _turns(architecture: str, path: Path, models: dict, settings: list, first: dict, args) -> dict:
    """The unthrottled runs, in turns: each setting's loop chunks, the paper-style baseline,
    onnxruntime's defaults, the preprocessing alone and the constant job."""
    base, uses_depth = read_metadata(path).frame, read_metadata(path).uses_depth
    turns = {"loop": {setting.name: [] for setting in settings}, "paper": [], "default": [], "constant": []}
    turns["preprocess"] = {key: [] for key in first}
    steps, baseline_steps = max(1, args.steps // args.rounds), max(2, args.baseline_steps // args.rounds)
    for _ in range(args.rounds):
        for setting in settings:
            turns["loop"][setting.name].append(run_loop(models[setting.name], steps, None, setting))
        turns["paper"] += paper_baseline(architecture, baseline_steps, base)
        turns["default"].append(run_loop(path, steps, None, ORT_DEFAULTS))
        for key in turns["preprocess"]:
            turns["preprocess"][key] += preprocess_alone(uses_depth, steps, first[key], base)
        turns["constant"] += constant_job(steps, settings[0])
    return turns


def _record(setting: Setting, model: Path, base: FrameSpec, chunks: list, paced: dict) -> dict:
    from benchmarks.macs import count_bytes, count_macs

    macs = count_macs(model)
    record = {
        "setting": setting.name,
        "filter": spec_of(setting, base).filter,
        "resolution": f"{base.raw_width}x{base.raw_height}",
        "aligned_by_librealsense": paced[setting.name, 30][0]["aligned"],
        "macs": macs["total"],
        "macs_int8": macs["int8"],
        "bytes": count_bytes(model),
        "memory": loop_record(chunks),
    }
    for fps in (30, 60):  # at the camera's pace, where a spinning thread competes with the camera's own
        if (setting.name, fps) in paced:
            record[f"paced_{fps}"] = loop_record(paced[setting.name, fps])
    return record


PAPER = "paper-style pipeline"


def paced_turns(architecture: str, models: dict, settings: list[Setting], args) -> dict[tuple, list]:
    """Frames offered at the camera's rate, 30 fps for every setting and 60 for the first (and
    those with the dashboard), beside the paper-style pipeline at both (through the same loop,
    camera and alignment as the first setting), all in turns, `args.rounds` times: chunks by
    (setting name or PAPER, fps)."""
    frames = max(1, args.paced_frames // args.rounds)
    runs = [(setting.name, models[setting.name], setting, 30) for setting in settings]
    runs += [(s.name, models[s.name], s, 60) for s in settings if s is settings[0] or s.dashboard]
    frame = read_metadata(models[settings[0].name]).frame
    runs += [(PAPER, None, settings[0], fps) for fps in (30, 60)]
    chunks: dict[tuple, list] = {}
    for _ in range(args.rounds):
        for name, model, setting, fps in runs:
            driver = PaperPipeline(architecture, frame) if model is None else model
            chunks.setdefault((name, fps), []).append(run_loop(driver, frames, fps, setting))
    return chunks


BUNDLED = Path(edge.__file__).parent / "sim" / "models"  # the models the package ships


def bundled_models() -> list[Path]:
    """The bundled models, EARLY-LSTM (the headline's) first."""
    return sorted(BUNDLED.glob("*.onnx"), key=lambda path: (path.stem != "early-lstm", path.name))


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="edge-bench", description=__doc__.splitlines()[0])
    parser.add_argument(
        "files", nargs="*", type=Path, metavar="MODEL.onnx",
        help="exported models to measure as they are (their resolution, depth path and threads); "
        "default: the bundled models, then the architectures",
    )  # fmt: skip
    parser.add_argument(
        "--models", nargs="*", default=None,
        help="architectures, untrained at the paper's 848x480 (default: all 20, after the bundled models)",
    )  # fmt: skip
    parser.add_argument("--steps", type=int, default=1000, help="loop steps per model (unthrottled)")
    parser.add_argument("--paced-frames", type=int, default=300, help="frames offered at 30 and at 60 fps")
    parser.add_argument("--baseline-steps", type=int, default=100, help="steps for each baseline")
    parser.add_argument("--explore", nargs="*", default=["early-lstm"], help="models for the settings sweep")
    parser.add_argument(
        "--setting",
        default=EDGE_RUN.name,
        metavar="NAME",
        help="the setting every model is measured in first, against both baselines (default: "
        "edge-run's; e.g. 'int8, 2 threads, no spin')",
    )
    parser.add_argument(
        "--rounds", type=int, default=4, help="turns a model's settings and baselines take (against noise)"
    )
    parser.add_argument("--cores", default="0,1", help="CPU cores to pin to (default 0,1)")
    parser.add_argument("--out", type=Path, default=Path("out/bench"), help="output directory")
    parser.add_argument(
        "--dashboard",
        action="store_true",
        help="also each model with the dashboard served and a browser polling",
    )
    parser.add_argument("--quick", action="store_true", help="CI smoke: EARLY-LSTM, few steps, < 1 minute")
    parser.add_argument(
        "--tune",
        nargs="?",
        const="",
        metavar="MODEL.onnx",
        help="measure the loop's threads and spinning here and pick the fastest (for MODEL.onnx, "
        "default: an EARLY-LSTM at the car's resolution); --config CAR.toml gets the winner",
    )
    parser.add_argument("--config", type=Path, help="with --tune: the car's config to write the winner into")
    parser.add_argument(
        "--tune-fps",
        type=float,
        metavar="FPS",
        help="with --tune: frames offered at the camera's rate (e.g. 30), the settings weighed by CPU too",
    )
    parser.add_argument(
        "--cpu-budget",
        type=float,
        metavar="MS",
        help="with --tune-fps: the most CPU per frame a setting may use (default half the frame period)",
    )
    return parser


def _parse(argv: list[str] | None) -> tuple[argparse.Namespace, list[Path]]:
    """The arguments, checked, and the shipped model files to measure."""
    parser = _parser()
    args = parser.parse_args(argv)
    shipped = list(args.files) if args.files or args.models is not None else bundled_models()
    args.models = args.models if args.models is not None else [] if args.files else list(ARCHITECTURES)
    if args.quick:
        shipped, args.models, args.explore = [], ["early-lstm"], []
        args.steps, args.paced_frames, args.baseline_steps, args.rounds = 100, 60, 20, 2
    if args.tune_fps is not None and args.tune is None:
        parser.error("--tune-fps goes with --tune")
    if args.cpu_budget is not None and args.tune_fps is None:
        parser.error("--cpu-budget goes with --tune-fps")
    if args.setting not in SETTINGS:
        parser.error(f"unknown setting {args.setting!r}; choose from: " + "; ".join(map(repr, SETTINGS)))
    unknown = sorted(set(args.models + args.explore) - set(ARCHITECTURES))
    if unknown:
        parser.error(f"unknown architectures {', '.join(unknown)}; choose from {', '.join(ARCHITECTURES)}")
    for file in shipped:
        if not file.is_file():
            parser.error(f"{file}: no such model file")
        try:
            read_metadata(file)
        except EdgeError as error:
            parser.error(f"{file}: {error}")
    return args, shipped


def _environment() -> dict:
    """What the figures were measured on."""
    here = cpu()
    environment = {
        "cpu": here["model"],
        "cpu_class": here["cpu_class"],
        "isa": here["isa"],
        "cores": sorted(os.sched_getaffinity(0)),
        "python": platform.python_version(),
        "onnxruntime": ort.__version__,
        "numpy": np.__version__,
        "edge": edge.__version__,
    }
    try:
        import torch

        environment["torch"] = torch.__version__
    except ImportError:
        pass
    return environment


def _settings_for(architecture: str, path: Path, args) -> list[Setting]:
    """The settings a model is measured in: --setting first (and with the dashboard), the RGB-D
    path aligned in the graph beside rs.align, and every setting for the models explored."""
    first = SETTINGS[args.setting]
    settings = [first] + ([with_dashboard(first)] if args.dashboard else [])
    metadata = read_metadata(path)
    if metadata.uses_depth and spec_of(first, metadata.frame).depth_align_at != "model":
        settings.append(ALIGNED_IN_MODEL)
    if architecture in args.explore:
        settings += [setting for setting in SETTINGS.values() if setting not in settings]
    return settings


def main(argv: list[str] | None = None) -> int:
    args, shipped = _parse(argv)
    cores = {int(core) for core in args.cores.split(",")}
    os.sched_setaffinity(0, cores & set(range(os.cpu_count() or 1)) or cores)
    warnings.simplefilter("ignore")
    args.out.mkdir(parents=True, exist_ok=True)
    if args.tune is not None:
        from benchmarks.tune import tune

        model = Path(args.tune) if args.tune else None
        model = model or export_models(["early-lstm"], args.out / "models", 32)["early-lstm"]
        steps = args.paced_frames if args.tune_fps else args.steps
        tune(model, args.config, max(1, steps // args.rounds), args.rounds, args.tune_fps, args.cpu_budget)
        return 0
    paths = export_models(sorted(set(args.models)), args.out / "models", 2 if args.quick else 32)
    environment = _environment()
    cpu_label = f"{environment['cpu']} ({environment['cpu_class']}: {' '.join(environment['isa'])})"
    peaks = machine_peaks()
    records, latencies = [], {}
    # The shipped files as they are first, then the architectures at the paper's resolution.
    targets = [(file.name, read_metadata(file).architecture, file, True) for file in shipped]
    targets += [(name, name, paths[name], False) for name in args.models]
    for name, architecture, path, as_shipped in tqdm(targets, desc="bench", unit="model"):
        settings = _settings_for(architecture, path, args)
        measured, latencies[name] = bench_model(architecture, path, settings, args)
        measured[0].update(peaks=peaks, roofline=roofline(measured[0], peaks))
        extra = {"architecture": architecture, "shipped": str(path) if as_shipped else ""}
        records += [{"model": name, **extra, **record, **environment} for record in measured]
    (args.out / "results.json").write_text(json.dumps(records, indent=2))
    table = markdown(records, cpu_label)
    (args.out / "results.md").write_text(table)
    (args.out / "summary.md").write_text(summary(records))
    plot(latencies, args.out / "latency.png", args.setting)
    print(table)
    print(f"wrote results.json, results.md, summary.md and latency.png in {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
