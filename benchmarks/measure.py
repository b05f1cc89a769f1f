"""The measurement core under both edge-bench CLIs (`benchmarks.bench`, `benchmarks.tune`): the
real edge-run loop with mocked devices (a librealsense software camera, a drained
pseudo-terminal VESC), unthrottled or paced at the camera's rate, and its figures.

A model runs as edge-run runs it: at its own raw resolution, with the depth path its metadata
asks for (librealsense's `rs.align` where depth is aligned by the camera; the graph's own where
it is aligned at model resolution), unless a setting says otherwise.
"""

from __future__ import annotations

import contextlib
import json
import os
import resource
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import onnxruntime as ort

from benchmarks.settings import EDGE_RUN, Setting
from runtime.config import load_config
from runtime.cpu_latency import cores_held_awake
from runtime.inference import OnnxPolicy, session_options
from runtime.loop import DriveLoop, LoopOptions, StopRequest
from runtime.telemetry import Telemetry

STAGES = ("wait_ms", "infer_ms", "write_ms", "total_ms")
WARMUP_STEPS = 5  # left out of each measurement: a session's first calls are slower


def percentiles(values) -> dict[str, float]:
    values = np.asarray(values, dtype=np.float64)
    return {
        "p50": float(np.percentile(values, 50)),
        "p90": float(np.percentile(values, 90)),
        "p99": float(np.percentile(values, 99)),
        "max": float(values.max()),
    }


def steady(times: list[float]) -> list[float]:
    """The times without the first few calls: a session's first calls are slower."""
    return times[min(WARMUP_STEPS, len(times) // 10) :]


def pin_workers(options: ort.SessionOptions, cpus: list[int]) -> ort.SessionOptions:
    """onnxruntime's worker threads one per CPU, from the second on (the thread that calls
    `run` takes the first share of every node; onnxruntime leaves its affinity alone)."""
    workers = options.intra_op_num_threads - 1
    if workers > 0:  # onnxruntime numbers processors from 1; one entry per worker thread
        pins = [str(cpus[(i + 1) % len(cpus)] + 1) for i in range(workers)]
        options.add_session_config_entry("session.intra_op_thread_affinities", ";".join(pins))
    return options


def open_policy(model: Path, setting: Setting, cores: list[int]) -> OnnxPolicy:
    """The model with the setting's session options (onnxruntime's own, for ORT_DEFAULTS)."""
    options = session_options(setting.threads, setting.spinning)
    options = ort.SessionOptions() if setting.ort_defaults else options
    return OnnxPolicy(model, options=pin_workers(options, cores) if setting.pinned else options)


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


@contextlib.contextmanager
def real_time(priority: int | None):
    """The calling thread under SCHED_FIFO at `priority` (None: as it is), put back after."""
    if priority is None:
        yield False
        return
    before, parameters = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError):
        yield False
        return
    try:
        yield True
    finally:
        os.sched_setscheduler(0, before, parameters)


def _aligned(policy, setting: Setting, fps: float | None) -> bool:
    """Whether librealsense aligns depth to color in this run: as edge-run decides for the model
    (`runtime.cli.aligns_depth`), unless the setting says; never unthrottled (no librealsense)."""
    from runtime.cli import aligns_depth

    if fps is None:
        return False
    if setting.aligned is not None:
        return setting.aligned
    return aligns_depth(load_config(), policy, policy.frame)


def run_loop(model, steps: int, fps: float | None, setting: Setting = EDGE_RUN) -> dict:
    """The edge-run loop for `steps` steps on `model` (an ONNX file, opened with the setting's
    session options, or a policy that fits the loop, such as the paper-style pipeline). fps
    None: frames from memory as fast as the loop takes them (throughput); otherwise frames
    pushed through a librealsense software_device at `fps`, at the model's raw resolution
    (drops, and latency from the moment a frameset was handed to librealsense). Returns a
    chunk for `loop_record`: telemetry rows, drops, frame→command latencies, CPU per step."""
    from benchmarks.mock_devices import DrainedPort
    from runtime.arming import Arming
    from runtime.dashboard import Preview
    from runtime.vesc import Vesc

    settings = {"output.summary_s": 0.0, "model.threads": setting.threads, "camera.timeout_ms": 1000}
    # Nobody stands beside a benchmark: the loop arms itself, as in the simulator.
    config = load_config(None, {**settings, "safety.require_arm": False})
    cores = sorted(os.sched_getaffinity(0))
    policy = open_policy(model, setting, cores) if isinstance(model, str | Path) else model
    spec = policy.frame
    steps += WARMUP_STEPS
    telemetry = Telemetry(capacity=max(steps, 256))
    arming = Arming.of(config.safety)
    preview = Preview() if setting.dashboard else None
    sent_at: dict[int, float] = {}
    halt, aligned = None, _aligned(policy, setting, fps)
    source, camera = _source(spec, fps, aligned)
    try:
        with contextlib.ExitStack() as stack:
            port = stack.enter_context(DrainedPort())
            stack.enter_context(source)
            if spec.aligns_in_graph and getattr(policy, "uses_depth", True):  # the camera's map, as edge-run
                policy.check_source(source.info)
            vesc = stack.enter_context(Vesc(port.port, config.steering, config.speed))
            if setting.dashboard:
                _serve_dashboard(stack, getattr(policy, "name", "model"), arming, vesc, telemetry, preview)
            stack.enter_context(cores_held_awake(setting.cpu_latency_us))
            if fps is not None:
                halt = camera.stream(sent_at=sent_at)
            options = LoopOptions(preview=preview)
            loop = DriveLoop(
                source, policy, vesc, config, arming, telemetry, StopRequest(), options, lambda *a, **k: None
            )
            if setting.pinned:
                os.sched_setaffinity(0, cores[:1])
            with real_time(setting.fifo_priority):
                result, cpu_s = _with_cpu_seconds(lambda: loop.run(max_steps=steps))
    finally:
        os.sched_setaffinity(0, cores)
        if halt is not None:
            halt.set()
    rows = telemetry.recent(steps)[WARMUP_STEPS:].copy()
    return {
        "rows": rows,
        "drops": int(result.drops),
        "frame_to_command_ms": [
            1e3 * (r["host_s"] - sent_at[r["frame_number"]]) for r in rows if r["frame_number"] in sent_at
        ],
        "offered_fps": fps,
        "aligned": aligned,
        "cpu_ms_per_step": 1e3 * cpu_s / max(steps, 1),
    }


def _with_cpu_seconds(call):
    """(call's result, the CPU seconds the whole process used meanwhile): all its threads (the
    camera's and librealsense's the same in every setting), so what spinning costs the camera
    driver and the watchdog counts."""
    used = resource.getrusage(resource.RUSAGE_SELF)
    result = call()
    after = resource.getrusage(resource.RUSAGE_SELF)
    return result, after.ru_utime + after.ru_stime - used.ru_utime - used.ru_stime


def _serve_dashboard(stack: contextlib.ExitStack, name: str, arming, vesc, telemetry, preview) -> None:
    """The dashboard served for the run, and a browser polling it."""
    from runtime.control import Control
    from runtime.dashboard import Dashboard

    board = Dashboard("127.0.0.1:0", Control(arming, vesc), telemetry, preview, {"model": name}, say=str)
    stack.enter_context(Browser(stack.enter_context(board).url))


def _source(spec, fps: float | None, aligned: bool):
    """(the loop's frame source, the software camera behind it or None): frames from memory
    as fast as the loop takes them, or a librealsense software_device offering them at `fps`."""
    from benchmarks.mock_devices import SoftwareCamera
    from runtime.realsense import RealSenseSource
    from runtime.synthetic_camera import SyntheticCamera

    if fps is None:
        return SyntheticCamera(spec, paced=False), None
    camera = SoftwareCamera(spec, fps=int(fps))
    source = RealSenseSource(
        spec.raw_width, spec.raw_height, int(fps), align_depth_to_color=aligned, device=camera.device
    )
    return source, camera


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
