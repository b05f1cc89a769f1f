"""OpenVINO's execution provider beside onnxruntime's own CPU provider, on one exported model:
`python -m benchmarks.openvino MODEL.onnx` (needs `pip install onnxruntime-ep-openvino`, a
plugin for the stock onnxruntime; not a dependency: it did not win here, docs/benchmarks.md).

Prints, in one run and taking turns: step latency (p50, p99), the steering's largest
difference from the CPU provider over 32 recurrent steps (the export's tolerance is 1e-4
rad), and whether the preprocessing still gives the numbers the training data was built
with, bit for bit. OpenVINO runs with f32 pinned (on CPUs with AMX or AVX-512 BF16 its
default precision is bf16) and with its default precision.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

from edge.metadata import read_metadata
from edge.preprocess import downscale_depth, downscale_rgb, frame_feeds
from edge.preprocess_graph import build_preprocess_graph
from runtime.inference import session_options

F32 = {"load_config": json.dumps({"CPU": {"INFERENCE_PRECISION_HINT": "f32"}})}


def openvino_device():
    try:
        import onnxruntime_ep_openvino as plugin
    except ImportError:
        raise SystemExit(
            "benchmarks.openvino: the OpenVINO plugin is not installed; pip install onnxruntime-ep-openvino"
        ) from None
    ort.register_execution_provider_library("openvino", plugin.get_library_path())
    devices = [
        device
        for device in ort.get_ep_devices()
        if device.ep_name == plugin.get_ep_name() and device.ep_metadata.get("ov_device") == "CPU"
    ]
    if not devices:
        raise SystemExit("benchmarks.openvino: OpenVINO found no CPU device on this machine")
    return devices[0]


def sessions(model: bytes, device, threads: int) -> dict[str, ort.InferenceSession]:
    def openvino(options: dict) -> ort.InferenceSession:
        session = session_options(threads)
        session.add_provider_for_devices([device], options)
        return ort.InferenceSession(model, session)

    return {
        "cpu": ort.InferenceSession(model, session_options(threads), providers=["CPUExecutionProvider"]),
        "openvino f32": openvino(F32),
        "openvino default": openvino({}),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser("python -m benchmarks.openvino", description=__doc__.splitlines()[0])
    parser.add_argument("model", type=Path)
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    ort.set_default_logger_severity(3)  # the plugin warns that shape ops stay on the CPU provider
    device = openvino_device()
    meta = read_metadata(args.model)
    spec = meta.frame
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (spec.raw_height, spec.raw_width, 3), dtype=np.uint8)
    depth = rng.integers(300, 9000, (spec.raw_height, spec.raw_width), dtype=np.uint16)
    depth[rng.random(depth.shape) < 0.2] = 0  # holes, as the D435 gives
    feeds = frame_feeds(rgb, depth if meta.uses_depth else None)
    state = {s.input: np.zeros(s.shape, np.float32) for s in meta.state}
    runs = sessions(args.model.read_bytes(), device, args.threads)
    outputs = ["steering"] + [s.output for s in meta.state]

    errors = dict.fromkeys(runs, 0.0)
    states = {name: dict(state) for name in runs}
    for _ in range(32):
        steps = {name: session.run(outputs, {**feeds, **states[name]}) for name, session in runs.items()}
        for name, (steering, *following) in steps.items():
            errors[name] = max(errors[name], abs(float(steering[0]) - float(steps["cpu"][0][0])))
            states[name] = {s.input: value for s, value in zip(meta.state, following, strict=True)}
    graph = build_preprocess_graph(spec, meta.uses_depth).SerializeToString()
    exact = {}
    for name, session in sessions(graph, device, args.threads).items():
        small = session.run(None, feeds)
        reference = [downscale_rgb(rgb, spec)] + ([downscale_depth(depth, spec)] if meta.uses_depth else [])
        exact[name] = sum(int((a[0] != b).sum()) for a, b in zip(small, reference, strict=True))

    times = {name: [] for name in runs}
    for _ in range(4):  # turns, so that a slow spell falls on all alike
        for name, session in runs.items():
            feed = {**feeds, **state}
            for _ in range(10):
                session.run(outputs, feed)
            for _ in range(args.steps // 4):
                start = time.perf_counter()
                session.run(outputs, feed)
                times[name].append(1e3 * (time.perf_counter() - start))
    print(f"{args.model.name} ({meta.architecture}), {args.threads} threads, onnxruntime {ort.__version__}")
    print(
        "| provider | step p50 ms | step p99 ms | max |Δ steering| vs cpu, 32 steps "
        "| preprocessing pixels ≠ training |"
    )
    print("|---|---|---|---|---|")
    for name in runs:
        p50, p99 = np.percentile(times[name], [50, 99])
        print(f"| {name} | {p50:.2f} | {p99:.2f} | {errors[name]:.1e} | {exact[name]} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
