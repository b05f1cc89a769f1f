"""The paper's closed-loop study, in the simulator: `python -m edge.analysis closed-loop`.

Models: given as checkpoints or as their ONNX exports (the study's models kept in
results/study/models, so a later run drives them without training again), or picked from a
sweep's open-loop table by the paper's double grouping (the best two cores of each extractor and
the best two extractors of each core, by test MSE). Each checkpoint is exported (parity-checked)
and driven through `edge-run --sim` — the real loop, model file and serial bytes — on the test
layout clean, with the paper's Gaussian noise of variance 0.1/0.2/0.3 at the model's input
(clipped and unclipped), with sensor-like noise on the raw pixels, with the paper's frame drops
(23 of 30 fps; `--drops-curve` adds 25 → 10), and in the out-of-distribution hall (intersection,
roundabout exit, static and moving obstacles, reflective foil). TinyLidarNet, when given, drives
the clean test layout and the foil hall beside them. Output: `report.md` with the tables, one
crash map per run, the drops curve and attention figures (VisualBackProp, clean and noisy). The
conditions and the paper's outcomes are `edge.analysis.conditions`'; the rows and the report,
`edge.analysis.study_report`'s.
"""

from __future__ import annotations

import itertools
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from edge.analysis.conditions import CONDITIONS, slug, track_file
from edge.analysis.study_report import Run, drops_curve, write_report
from edge.ray_tasks import as_finished
from edge.sim.expert import TRAINING_DUTY


class StudyError(RuntimeError):
    """The study cannot go on (a signal stopped it, or an extra is missing); the runs it
    finished are kept in study.json."""


def select_models(table: dict[str, dict], per_group: int = 2) -> list[str]:
    """The paper's double grouping over an open-loop table {architecture: {test_mse_e3_mean}}:
    the best `per_group` cores of each extractor ∪ the best `per_group` extractors of each core,
    best first."""
    score = {name: row["test_mse_e3_mean"] for name, row in table.items()}
    chosen = set()
    for position in (0, 1):  # 0: group by extractor (pick cores), 1: group by core (pick extractors)
        groups: dict[str, list[str]] = {}
        for name in score:
            groups.setdefault(name.split("-")[position], []).append(name)
        for members in groups.values():
            chosen.update(sorted(members, key=score.get)[:per_group])
    return sorted(chosen, key=score.get)


def _run_row(
    model: str,
    condition: str,
    track: str,
    report,
    plot: Path,
    laps_target: float,
    outcome=None,
    telemetry=None,
) -> Run:
    steering = np.asarray(report.steering)
    changes = np.abs(np.diff(steering)) if len(steering) > 1 else np.zeros(1)
    total = telemetry["total_ms"] if telemetry is not None and len(telemetry) else None
    return Run(
        model,
        condition,
        track,
        round(report.laps, 3),
        report.crashed,
        report.crash_fraction,
        [round(t, 2) for t in report.lap_times_s],
        float(changes.mean()),
        float(np.percentile(total, 50)) if total is not None else None,
        float(np.percentile(total, 99)) if total is not None else None,
        plot.name,
        laps_target,
        int((telemetry["armed"] == 0).sum()) if telemetry is not None else None,
        outcome.result.stalls if outcome is not None else None,
    )


def drive_model(onnx: Path, track: str, laps: float, duty: float | None, overrides: dict, plot: Path):
    """One closed-loop run of an exported model through edge-run's own session (the simulator
    rig), at `duty` or (None) the duty the model was trained at, as `edge-run --sim` drives it;
    the whole run's telemetry is written beside the plot. Returns (outcome, telemetry)."""
    from edge.metadata import read_metadata
    from edge.sim.closed_loop import drive
    from runtime.config import load_config
    from runtime.telemetry import read_telemetry

    telemetry = plot.with_suffix(".telemetry")
    settings = {
        "model.path": str(onnx),
        "camera.source": "sim",
        "sim.track": track,
        "sim.laps": laps,
        "sim.plot": str(plot),
        "output.telemetry": str(telemetry),
        **overrides,
    }
    if duty is None:  # the duty it was trained at, where its metadata says; else speed.duty
        duty = read_metadata(onnx).trained_duty
    outcome = drive(load_config(None, settings if duty is None else {**settings, "speed.duty": duty}))
    if outcome.result.reason.startswith("signal "):
        # The session stopped the car for a signal sent to the study: that ends the study, it
        # is not the model's result (a run cut short would be kept as done).
        raise StudyError(f"{plot.stem}: {outcome.result.reason}; finished runs are kept in study.json")
    return outcome, read_telemetry(telemetry)


def attention_figure(checkpoint: Path, out: Path, name: str, positions=(0.1, 0.35, 0.6, 0.85)) -> Path:
    """VisualBackProp on test-layout frames rendered at a few places along the lap, clean and
    with noise of variance 0.2: one PNG, a row per place, `attention-NAME.png` (the model's name
    in the study: two models of one architecture keep a figure each)."""
    import cv2
    import torch

    from edge.analysis.figures import depth_view, overlay
    from edge.analysis.inputs import load_model
    from edge.analysis.robustness import add_noise
    from edge.analysis.visualbackprop import visual_backprop
    from edge.input_noise import InputNoise
    from edge.preprocess import model_input
    from edge.preprocess_graph import Downscaler
    from edge.sim.camera_model import CameraModel
    from edge.sim.progress import start_state
    from edge.sim.track import Track
    from edge.sim.world import World

    model, spec = load_model(checkpoint)
    track = Track.load("test-hall")
    rows, downscaler = [], Downscaler(spec)
    # A model whose graph aligns depth sees the depth camera's own frames, aligned as on the car.
    camera = CameraModel(width=spec.raw_width, height=spec.raw_height, depth_aligned=not spec.aligns_in_graph)
    calibration = camera.depth_to_color_at(spec.model_width, spec.model_height, spec.depth_units_m)
    with World(track, camera) as world:
        for fraction in positions:
            rgb, depth = world.render(start_state(track, fraction * track.length_m))
            small_rgb, small_depth = downscaler(rgb, depth, calibration)
            frame = torch.from_numpy(
                model_input(small_rgb, small_depth if model.config.uses_depth else None, spec.depth_units_m)
            )[None]
            noisy = add_noise(frame, InputNoise(0.2))
            panels = [small_rgb]
            for inputs in (frame, noisy):
                shown = (inputs[0, :3].permute(1, 2, 0).numpy() * 255).astype(np.uint8)
                for key, mask in visual_backprop(model, inputs).items():
                    base = depth_view(inputs[0, 3].numpy()) if key == "depth" else shown
                    panels.append(overlay(base, mask[0].numpy()))
            rows.append(np.concatenate(panels, axis=1))
    path = out / f"attention-{name}.png"
    cv2.imwrite(str(path), np.concatenate(rows, axis=0)[..., ::-1])
    return path


def run_study(
    checkpoints: list[Path],
    out: Path,
    laps: float = 5.0,
    duty: float | None = None,
    lidar: Path | None = None,
    conditions=CONDITIONS,
    ray_address: str | None = None,
    int8_calibration: list[Path] | None = None,
) -> Path:
    """Drives every model in every condition (one after another, or as Ray tasks with
    `ray_address`: `local`, `auto` or `host:port`, as edge-sweep), each at `duty` or (None) its
    own training duty, then writes the report. With `int8_calibration` (episodes or .npz files,
    as `edge-export --calibration`) each model is also driven as its int8 export, named
    `<name>-int8`."""
    out = out.resolve()  # Ray workers start elsewhere
    out.mkdir(parents=True, exist_ok=True)
    models = study_models(checkpoints, out, int8_calibration)
    weights = {name: weights_sha(path) for name, path in models}
    if lidar is not None:
        weights["tinylidarnet"] = weights_sha(lidar)
    done = finished_runs(out, laps, weights)
    report = _Report(out, [c for c, _, _ in conditions], laps)
    report.names, report.runs, report.figures = _kept(out, models, done, lidar, report.conditions)
    jobs = []
    for (model, path), (condition, track, overrides) in itertools.product(models, conditions):
        if (model, condition) in done:
            report.runs.append(done[(model, condition)])
        else:
            jobs.append(
                (path, model, condition, track_file(out, condition, track), laps, duty, dict(overrides), out)
            )
    # TinyLidarNet (its own loop, in this process) drives the clean test layout and the foil hall.
    lidar_drives = [
        (condition, track)
        for condition, track in (("clean", "test-hall"), ("out of distribution", "ood-hall"))
        if lidar is not None and condition in report.conditions
    ]
    if lidar_drives:
        report.names.append("tinylidarnet")
        report.runs += [done[key] for c, _ in lidar_drives if (key := ("tinylidarnet", c)) in done]
    lidar_left = sum(("tinylidarnet", c) not in done for c, _ in lidar_drives)
    report.expected = len(report.runs) + len(jobs) + lidar_left
    report.save()  # the report of the runs kept, before the first drive
    for run in _drive_all(jobs, ray_address):
        run.weights = weights[run.model]
        report.runs.append(run)
        report.save()
    report.figures += _attention_figures(checkpoints, out)
    for condition, track in lidar_drives:
        if ("tinylidarnet", condition) not in done:
            report.runs.append(drive_lidar_row(lidar, condition, track, laps, duty or TRAINING_DUTY, out))
            report.runs[-1].weights = weights["tinylidarnet"]
            report.save()
    report.save()
    return report.save(drops_curve(report.runs, out))


@dataclass
class _Report:
    """The study's rows (`runs`, in its columns' order `names`) and its report of what has
    finished, the rest marked as not yet driven (of `expected` drives)."""

    out: Path
    conditions: list[str]
    laps: float
    names: list[str] = field(default_factory=list)
    runs: list[Run] = field(default_factory=list)
    figures: list[Path] = field(default_factory=list)
    expected: int = 0

    def save(self, curve=None) -> Path:
        """The rows and the report, after every drive, so that an interrupted study has its
        report; the rows in the columns' order, so that the next run finds it."""
        names = self.names
        self.runs.sort(key=lambda run: names.index(run.model) if run.model in names else len(names))
        (self.out / "study.json").write_text(json.dumps([run.__dict__ for run in self.runs], indent=2))
        return write_report(
            self.out, self.runs, names, self.conditions, self.laps, self.figures, self.expected, curve
        )


def _kept(out: Path, models: list, done: dict, lidar, conditions: list[str]) -> tuple[list, list, list]:
    """What the study keeps of its earlier runs: (the columns' names, the runs and the attention
    figures of the models studied before and not given now). A study is extended model by model
    (the models of a previous run need not be at hand again); a model studied before keeps its
    column, driven again or not; new models come after."""
    given = {name for name, _ in models} | ({"tinylidarnet"} if lidar else set())
    kept = [name for name in dict.fromkeys(model for model, _ in done) if name not in given]
    runs = [run for (model, cond), run in done.items() if model in kept and cond in conditions]
    figures = [path for name in kept if (path := out / f"attention-{name}.png").exists()]
    names = [name for name in kept if name != "tinylidarnet"] + [name for name, _ in models]
    before = list(dict.fromkeys(row["model"] for row in _rows(out)))
    names.sort(key=lambda name: before.index(name) if name in before else len(before))
    names += ["tinylidarnet"] if "tinylidarnet" in kept else []
    return names, runs, figures


def _attention_figures(checkpoints: list[Path], out: Path) -> list[Path]:
    """Each model's attention maps: drawn from a PyTorch checkpoint, or kept from before."""
    figures = []
    for checkpoint in checkpoints:
        name = model_name(checkpoint)
        if checkpoint.suffix != ".onnx":  # the attention maps need the PyTorch model
            figures.append(attention_figure(checkpoint, out, name))
        elif (figure := out / f"attention-{name}.png").exists():
            figures.append(figure)
    return figures


def finished_runs(out: Path, laps: float, weights: dict | None = None) -> dict[tuple[str, str], Run]:
    """Runs already in the study (same model, condition and laps, its crash map there), by
    (model, condition): kept, not driven again, so a study can be interrupted, or extended by
    more models, and rerun. A model in `weights` (name: `weights_sha`) keeps only the rows
    driven with those very weights: one trained again is driven again unless it came out the
    same."""
    done = {}
    weights = weights or {}
    for row in _rows(out):
        same = row["model"] not in weights or row.get("weights") == weights[row["model"]]
        if row.get("laps_target") == laps and (out / row["plot"]).exists() and same:
            done[(row["model"], row["condition"])] = Run(**row)
    return done


def _rows(out: Path) -> list[dict]:
    """The study's rows so far (study.json), in the order they were driven."""
    return json.loads((out / "study.json").read_text()) if (out / "study.json").is_file() else []


def weights_sha(onnx_path: Path) -> str:
    """sha256 of a model's weights (its ONNX initializers, by name): the same for two exports
    of the same weights, whatever else the files say."""
    import hashlib

    import onnx
    from onnx import numpy_helper

    digest = hashlib.sha256()
    for tensor in sorted(onnx.load(str(onnx_path)).graph.initializer, key=lambda t: t.name):
        digest.update(tensor.name.encode())
        digest.update(numpy_helper.to_array(tensor).tobytes())
    return digest.hexdigest()


def model_name(checkpoint: Path) -> str:
    """A model's name in the study: its run directory's (for best.pt), else its file's."""
    return checkpoint.parent.name if checkpoint.name == "best.pt" else checkpoint.stem


def study_models(checkpoints: list[Path], out: Path, int8_calibration=None) -> list[tuple[str, Path]]:
    """(name, ONNX file) of each checkpoint, exported into `out` once (named by its run
    directory), and its int8 export after it with `int8_calibration`. A model given as an
    exported .onnx (a study's model kept from an earlier run) is driven as it is."""
    from export.onnx_export import export_checkpoint
    from export.quantize import quantize_model

    models: list[tuple[str, Path]] = []
    for checkpoint in checkpoints:
        name = model_name(checkpoint)
        if any(name == known for known, _ in models):
            raise ValueError(f"{checkpoint}: two models named {name}; rename one run directory")
        onnx = checkpoint if checkpoint.suffix == ".onnx" else out / f"{name}.onnx"
        if not onnx.exists():
            export_checkpoint(checkpoint, onnx)
        models.append((name, onnx))
        if int8_calibration:
            int8 = out / f"{name}-int8.onnx"
            if not int8.exists():
                print(f"{int8.name}: {quantize_model(onnx, int8, int8_calibration)}")
            models.append((f"{name}-int8", int8))
    return models


def drive_lidar_row(lidar: Path, condition: str, track: str, laps: float, duty: float, out: Path) -> Run:
    """TinyLidarNet's drive (its own loop, in this process) and its row."""
    from edge.baselines.tinylidarnet import OnnxLidarPolicy, drive_lidar
    from edge.sim.track import Track

    plot, started = out / f"tinylidarnet-{slug(condition)}.png", time.monotonic()
    report = drive_lidar(Track.load(track), OnnxLidarPolicy(lidar), laps, duty)
    report.plot(Track.load(track), plot)
    run = _run_row("tinylidarnet", condition, track, report, plot, laps)
    run.wall_s = round(time.monotonic() - started, 1)
    return run


def drive_row(onnx: Path, name: str, condition: str, where: str, laps, duty, overrides, out: Path) -> Run:
    """One study run: the drive and its row (a Ray task, or called in this process)."""
    plot = out / f"{name}-{slug(condition)}.png"
    started = time.monotonic()
    outcome, telemetry = drive_model(onnx, where, laps, duty, overrides, plot)
    run = _run_row(name, condition, Path(where).stem, outcome.report, plot, laps, outcome, telemetry)
    run.wall_s = round(time.monotonic() - started, 1)
    return run


def _drive_all(jobs: list[tuple], ray_address: str | None):
    """Yields each job's Run as it finishes: in order here, or from Ray tasks (one CPU each:
    a drive renders on one core and steps the model beside it)."""
    from tqdm import tqdm

    if ray_address is None:
        for job in tqdm(jobs, desc="study", unit="run"):
            yield drive_row(*job)
        return
    try:
        yield from as_finished(
            drive_row, jobs, ray_address, StudyError, "study (Ray)", sigterm_interrupts=True
        )
    except KeyboardInterrupt:
        raise StudyError(
            "stopped by a signal: the drives in progress were cancelled; finished runs are kept in study.json"
        ) from None


def sweep_checkpoints(sweep: Path) -> list[Path]:
    """The models the double grouping picks from a sweep's open-loop table: for each, the run
    of the seed with the lowest test loss at the chosen learning rate."""
    data = json.loads((sweep / "open-loop.json").read_text())
    picked = []
    for architecture in select_models(data["table"]):
        rate = data["table"][architecture]["learning_rate"]
        runs = [r for r in data["runs"] if r["architecture"] == architecture and r["learning_rate"] == rate]
        picked.append(Path(min(runs, key=lambda r: r["test_loss"])["run"]) / "best.pt")
    return picked
