"""`edge-bench`: latency and throughput of the real `edge-run` loop on pinned cores, with
mocked devices (a librealsense software_device for the camera, a drained pseudo-terminal
for the VESC), beside the paper-style pipeline (Pillow + torch eager) and onnxruntime with
default options, measured in the same process.

Writes `results.json` (one record per model × setting), `results.md` (every figure),
`summary.md` (each model's first setting: edge-run's, or `--setting`'s) and `latency.png`.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import resource
import threading
import time
import urllib.request
import warnings
from pathlib import Path

import numpy as np
import onnxruntime as ort
from tqdm import tqdm

import edge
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
from edge.metadata import read_metadata
from edge.models import ARCHITECTURES
from edge.preprocess import FrameSpec, frame_feeds
from edge.synthetic_frames import synthetic_frames
from runtime.config import ModelSettings, load_config
from runtime.inference import OnnxPolicy, session_options
from runtime.loop import DriveLoop, StopRequest
from runtime.synthetic_camera import SyntheticCamera
from runtime.telemetry import Telemetry
from runtime.versions import cpu
from runtime.vesc import Vesc

STAGES = ("wait_ms", "infer_ms", "write_ms", "total_ms")
WARMUP_STEPS = 5  # left out of each measurement: a session's first calls are slower


def pin_workers(options: ort.SessionOptions, cpus: list[int]) -> ort.SessionOptions:
    """onnxruntime's worker threads one per CPU, from the second on (the thread that calls
    `run` takes the first share of every node; onnxruntime leaves its affinity alone)."""
    workers = options.intra_op_num_threads - 1
    if workers > 0:  # onnxruntime numbers processors from 1; one entry per worker thread
        pins = [str(cpus[(i + 1) % len(cpus)] + 1) for i in range(workers)]
        options.add_session_config_entry("session.intra_op_thread_affinities", ";".join(pins))
    return options


def percentiles(values: np.ndarray) -> dict[str, float]:
    values = np.asarray(values, dtype=np.float64)
    return {
        "p50": float(np.percentile(values, 50)),
        "p90": float(np.percentile(values, 90)),
        "p99": float(np.percentile(values, 99)),
        "max": float(values.max()),
    }


def export_models(
    architectures, directory: Path, parity_steps: int, spec: FrameSpec = SPEC
) -> dict[str, Path]:
    """Untrained, seeded models (latency does not depend on the weights), cached on disk."""
    from export.onnx_export import export_untrained

    return {
        architecture: export_untrained(architecture, directory, parity_steps, spec)
        for architecture in tqdm(architectures, desc=f"export ({spec.filter})", unit="model")
    }


class Browser:
    """What the dashboard page does, from a thread: the state every 200 ms, both previews
    every 250 ms."""

    def __init__(self, url: str):
        self.url, self.requests = url, 0
        self._halt = threading.Event()
        self._thread = threading.Thread(target=self._poll, name="browser", daemon=True)

    def __enter__(self) -> Browser:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._halt.set()
        self._thread.join(timeout=5)

    def _poll(self) -> None:
        since, next_images_s = 0, 0.0
        while not self._halt.wait(0.2):
            with urllib.request.urlopen(f"{self.url}state?since={since}", timeout=5) as response:
                since = json.loads(response.read())["count"]
            if time.monotonic() >= next_images_s:
                for kind in ("rgb", "depth"):
                    urllib.request.urlopen(f"{self.url}{kind}.jpg", timeout=5).read()
                next_images_s = time.monotonic() + 0.25
            self.requests += 1


def run_loop(model: Path, steps: int, fps: float | None, setting: Setting = EDGE_RUN) -> dict:
    """The edge-run loop for `steps` steps. fps None: frames from memory as fast as the loop
    takes them (throughput); otherwise frames pushed through a librealsense software_device
    at `fps` (drops, and latency from the moment a frameset was handed to librealsense).
    Returns a chunk for `loop_record`: telemetry rows, drops, frame→command latencies."""
    from benchmarks.mock_devices import DrainedPort, SoftwareCamera
    from runtime.arming import Arming
    from runtime.control import Control
    from runtime.dashboard import Dashboard, Preview
    from runtime.realsense import RealSenseSource

    settings = {"output.summary_s": 0.0, "model.threads": setting.threads, "camera.timeout_ms": 1000}
    # Nobody stands beside a benchmark: the loop arms itself, as in the simulator.
    config = load_config(None, {**settings, "safety.require_arm": False})
    cores = sorted(os.sched_getaffinity(0))
    options = session_options(setting.threads, setting.spinning)
    if setting.ort_defaults:
        options = ort.SessionOptions()
    policy = OnnxPolicy(model, options=pin_workers(options, cores) if setting.pinned else options)
    steps += WARMUP_STEPS
    telemetry = Telemetry(capacity=max(steps, 256))
    arming = Arming(require_person=False, warmup_steps=config.safety.arm_frames)
    preview = Preview() if setting.dashboard else None
    sent_at: dict[int, float] = {}
    halt = None
    if fps is None:
        source = SyntheticCamera(spec_of(setting), paced=False)
    else:
        camera = SoftwareCamera(SPEC, fps=int(fps))
        source = RealSenseSource(
            848, 480, int(fps), align_depth_to_color=setting.aligned, device=camera.device
        )
    try:
        with contextlib.ExitStack() as stack:
            port = stack.enter_context(DrainedPort())
            stack.enter_context(source)
            if policy.metadata.frame.aligns_in_graph:  # the camera's map, as edge-run takes it
                policy.check_source(source.info)
            vesc = stack.enter_context(Vesc(port.port, config.steering, config.speed))
            if setting.dashboard:
                about = {"model": model.name}
                board = Dashboard("127.0.0.1:0", Control(arming, vesc), telemetry, preview, about, say=str)
                stack.enter_context(Browser(stack.enter_context(board).url))
            if fps is not None:
                halt = camera.stream(sent_at=sent_at)
            loop = DriveLoop(
                source, policy, vesc, config, telemetry, stop=StopRequest(), print_fn=lambda *a, **k: None,
                arming=arming, preview=preview,
            )  # fmt: skip
            if setting.pinned:
                os.sched_setaffinity(0, cores[:1])
            used = resource.getrusage(resource.RUSAGE_SELF)
            result = loop.run(max_steps=steps)
            after = resource.getrusage(resource.RUSAGE_SELF)
    finally:
        os.sched_setaffinity(0, cores)
        if halt is not None:
            halt.set()
    rows = telemetry.recent(steps)[WARMUP_STEPS:].copy()
    frame_to_command = [
        1e3 * (row["host_s"] - sent_at[row["frame_number"]]) for row in rows if row["frame_number"] in sent_at
    ]
    # The CPU the whole process used per step, all its threads (the camera's and librealsense's
    # the same in every setting): what spinning costs the camera driver and the watchdog.
    cpu_s = after.ru_utime + after.ru_stime - used.ru_utime - used.ru_stime
    return {
        "rows": rows,
        "drops": int(result.drops),
        "frame_to_command_ms": frame_to_command,
        "offered_fps": fps,
        "cpu_ms_per_step": 1e3 * cpu_s / max(steps, 1),
    }


def loop_record(chunks: list[dict]) -> dict:
    """One record from the chunks of one setting, taken in turns with the other settings."""
    rows = np.concatenate([chunk["rows"] for chunk in chunks])
    record = {stage: percentiles(rows[stage]) for stage in STAGES}
    spans = [chunk["rows"]["host_s"][-1] - chunk["rows"]["host_s"][0] for chunk in chunks]
    intervals = sum(len(chunk["rows"]) - 1 for chunk in chunks)
    record["fps"] = float(intervals / sum(spans)) if sum(spans) > 0 else 0.0
    record["steps"] = int(len(rows))
    record["drops"] = sum(chunk["drops"] for chunk in chunks)
    record["cpu_ms_per_step"] = float(np.mean([chunk["cpu_ms_per_step"] for chunk in chunks]))
    if chunks[0]["offered_fps"] is not None:
        record["frame_to_command_ms"] = percentiles(sum((c["frame_to_command_ms"] for c in chunks), []))
        record["offered_fps"] = chunks[0]["offered_fps"]
    return record


def paper_baseline(architecture: str, steps: int) -> list[float]:
    """The paper's way on the car: Pillow Lanczos resize, then a torch eager step (ms per step,
    the first few left out)."""
    import torch
    from PIL import Image

    from edge.camera import D435I_NOMINAL
    from edge.models import build_model

    torch.manual_seed(0)
    model = build_model(architecture, intrinsics=D435I_NOMINAL).eval()
    state = model.initial_state(1)
    frames = list(synthetic_frames(SPEC, 8, seed=4))
    size = (SPEC.model_width, SPEC.model_height)
    times = []
    with torch.no_grad():
        for index in range(steps):
            rgb, depth = frames[index % len(frames)]
            start = time.perf_counter()
            small = np.asarray(Image.fromarray(rgb).resize(size, Image.LANCZOS), dtype=np.float32) / 255.0
            channels = [torch.from_numpy(small).permute(2, 0, 1)]
            if model.config.uses_depth:
                metres = Image.fromarray(depth.astype(np.float32) * 0.001, mode="F").resize(
                    size, Image.LANCZOS
                )
                channels.append(torch.from_numpy(np.asarray(metres))[None])
            steering, state = model.step(torch.cat(channels)[None], state)
            float(steering[0])
            times.append((time.perf_counter() - start) * 1e3)
    return _steady(times)


def _steady(times: list[float]) -> list[float]:
    """The times without the first few calls: a session's first calls are slower."""
    return times[min(WARMUP_STEPS, len(times) // 10) :]


def preprocess_alone(uses_depth: bool, steps: int, setting: Setting = EDGE_RUN) -> list[float]:
    """The preprocessing graph by itself (raw frames → the network's frames), with edge-run's
    session options: its share of a step, measured rather than inferred (ms per call)."""
    from edge.preprocess_graph import build_preprocess_graph

    spec = spec_of(setting)
    graph = build_preprocess_graph(spec, uses_depth, planar=True).SerializeToString()
    session = ort.InferenceSession(graph, session_options(setting.threads, setting.spinning))
    calibration = nominal_depth_to_color(spec.model_width, spec.model_height, spec.depth_units_m)
    calibration = calibration if uses_depth and spec.aligns_in_graph else None
    frames = [
        frame_feeds(rgb, depth if uses_depth else None, None, calibration)
        for rgb, depth in synthetic_frames(SPEC, 8, seed=4)
    ]
    times = []
    for index in range(steps):
        start = time.perf_counter()
        session.run(None, frames[index % len(frames)])
        times.append((time.perf_counter() - start) * 1e3)
    return _steady(times)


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
    return _steady([1e3 * _seconds(lambda: session.run(None, {"a": a})) for _ in range(steps)])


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
    from benchmarks.macs import count_bytes, count_macs

    metadata = read_metadata(path)
    uses_depth = metadata.uses_depth
    models, int8_errors = {}, {}
    for setting in settings:
        models[setting.name] = path
        if spec_of(setting) != metadata.frame:
            (models[setting.name],) = export_models([architecture], path.parent, 2, spec_of(setting)).values()
        if setting.int8:
            models[setting.name], report = int8_variant(models[setting.name], 16)
            int8_errors[setting.name] = report.steering_max_abs_error_rad
    chunks = {setting.name: [] for setting in settings}
    paper, default, constant = [], [], []

    # The preprocessing alone, once per filter and session options the settings use (with the
    # first setting that uses them), in the same turns.
    def alone(setting: Setting) -> tuple:
        return spec_of(setting), setting.threads, setting.spinning

    first: dict[tuple, Setting] = {}
    for setting in settings:
        first.setdefault(alone(setting), setting)
    preprocess = {key: [] for key in first}
    steps, baseline_steps = max(1, args.steps // args.rounds), max(2, args.baseline_steps // args.rounds)
    for _ in range(args.rounds):
        for setting in settings:
            chunks[setting.name].append(run_loop(models[setting.name], steps, None, setting))
        paper += paper_baseline(architecture, baseline_steps)
        default.append(run_loop(path, steps, None, ORT_DEFAULTS))
        for key in preprocess:
            preprocess[key] += preprocess_alone(uses_depth, steps, first[key])
        constant += constant_job(steps, settings[0])
    records = []
    for setting in settings:
        macs = count_macs(models[setting.name])
        record = {
            "setting": setting.name,
            "filter": setting.filter,
            "aligned_by_librealsense": setting.aligned,
            "macs": macs["total"],
            "macs_int8": macs["int8"],
        }
        record["bytes"] = count_bytes(models[setting.name])
        record["memory"] = loop_record(chunks[setting.name])
        # At the camera's pace, where a spinning thread competes with the camera's own.
        record["paced_30"] = loop_record([run_loop(models[setting.name], args.paced_frames, 30, setting)])
        if setting is settings[0] or setting.dashboard:
            record["paced_60"] = loop_record([run_loop(models[setting.name], args.paced_frames, 60, setting)])
        if setting.name in int8_errors:
            record["int8_steering_max_abs_error_rad"] = int8_errors[setting.name]
        if first[alone(setting)] is setting:
            record["preprocess"] = {"step_ms": percentiles(preprocess[alone(setting)])}
        records.append(record)
    records[0]["paper"] = {"step_ms": percentiles(paper)}
    records[0]["ort_default"] = {"step_ms": loop_record(default)["total_ms"]}  # e2e, in the same loop
    records[0]["ort_default"]["paced_30"] = loop_record([run_loop(path, args.paced_frames, 30, ORT_DEFAULTS)])
    records[0]["constant_job"] = {"step_ms": percentiles(constant)}
    return records, np.concatenate([chunk["rows"]["total_ms"] for chunk in chunks[settings[0].name]])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="edge-bench", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--models", nargs="*", default=list(ARCHITECTURES), help="architectures (default: all 20)"
    )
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
    args = parser.parse_args(argv)
    if args.quick:
        args.models, args.explore = ["early-lstm"], []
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
    paths = export_models(
        sorted(set(args.models + args.explore)), args.out / "models", 2 if args.quick else 32
    )
    here = cpu()
    cpu_label = f"{here['model']} ({here['cpu_class']}: {' '.join(here['isa'])})"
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
    peaks = machine_peaks()
    records, latencies = [], {}
    for architecture in tqdm(list(dict.fromkeys(args.models + args.explore)), desc="bench", unit="model"):
        first = SETTINGS[args.setting]
        settings = [first] + ([with_dashboard(first)] if args.dashboard else [])
        if read_metadata(paths[architecture]).uses_depth and first.align_at != "model":
            settings.append(ALIGNED_IN_MODEL)  # the car's RGB-D path, aligned in the graph
        if architecture in args.explore:
            settings += [setting for setting in SETTINGS.values() if setting not in settings]
        measured, latencies[architecture] = bench_model(architecture, paths[architecture], settings, args)
        measured[0].update(peaks=peaks, roofline=roofline(measured[0], peaks))
        records += [{"model": architecture, **record, **environment} for record in measured]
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
