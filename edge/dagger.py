"""`edge-dagger`: DAgger in the simulator, models that learn the bends they miss.

Each round the model drives the simulated car through the car's own session
(`edge.sim.closed_loop.drive`) on layouts of the training generator drawn with bends down to the
car's turning limit (`random_layout(tight=True)`: S-bends both ways, each layout driven both ways
round, each drive in a hall of its own), with the expert beside it (`sim.expert_takeover_m`): the
expert labels every frame the model drives into and, as a person with the override would, takes
the wheel where the car strays past the limit. The drives are recorded as `edge-run --record`
records (labels "expert", who drove each frame), built into the round's dataset (takeovers
weighing `correction_weight`), joined to the base dataset and the earlier rounds' (for training
only: the base's validation and test drives stay as they were), and the model is trained on from
where it is (`--init-from`) and exported for the next round. Each step leaves its output; a run
started again picks up at the first step without one.

    edge-dagger run --model START.onnx --dataset BASE --out RUN [--rounds 3] [--layouts 6] ...
    edge-dagger compare BEFORE.onnx AFTER.onnx --out DIR [--laps 2]

`compare` drives models without the expert on DAgger's validation layouts (`DAGGER_VALIDATION_SEEDS`,
declared before any DAgger model was trained) both ways and on the study's test layout both ways,
and says which layouts only one of them laps.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shutil
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from edge.errors import EdgeError
from edge.sim.car import CarParameters
from edge.sim.expert import TRAINING_DUTY
from edge.sim.hall import Hall
from edge.sim.layouts import (
    DAGGER_SEEDS,
    DAGGER_VALIDATION_SEEDS,
    LayoutError,
    random_layout,
    tightest_bends,
    write_layout,
)
from edge.sim.track import Track

FORMAT = "edge-dagger"
STEPS_PER_LAP = 2.0  # a drive is cut after twice the frames its laps take at the training speed


class DaggerError(EdgeError):
    pass


@dataclass(frozen=True)
class DaggerSettings:
    rounds: int = 3
    layouts: int = 6  # per round, each driven both ways round
    laps: float = 1.0  # per drive
    takeover_m: float = 0.3  # the expert takes the wheel this far from the centreline
    correction_weight: float = 2.0  # what a frame the expert drove weighs in training
    epochs: int = 4
    patience: int = 2
    learning_rate: float = 5e-4
    max_train_windows: int = 700
    seed: int = 0  # which layouts and halls the rounds draw
    keep_episodes: bool = False  # keep the rounds' recordings (about 0.3 MB a frame) once built


def round_layouts(round_index: int, count: int, seed: int) -> list[int]:
    """The seeds of the layouts round `round_index` drives: the first `count` that draw, from
    DAGGER_SEEDS + 1000 · seed + 100 · round (below the validation seeds)."""
    seeds, candidate = [], DAGGER_SEEDS + 1000 * seed + 100 * round_index
    while len(seeds) < count:
        if candidate >= min(DAGGER_VALIDATION_SEEDS):
            raise DaggerError(f"round {round_index}: its layout seeds would reach the validation layouts")
        try:
            random_layout(candidate, tight=True)
            seeds.append(candidate)
        except LayoutError:
            pass
        candidate += 1
    return seeds


def validation_layouts(count: int = 8) -> list[int]:
    """The first `count` of DAGGER_VALIDATION_SEEDS that draw."""
    seeds = []
    for seed in DAGGER_VALIDATION_SEEDS:
        try:
            random_layout(seed, tight=True)
            seeds.append(seed)
        except LayoutError:
            continue
        if len(seeds) == count:
            break
    return seeds


def layout_file(seed: int, reverse: bool, directory: Path) -> Path:
    """The tight layout of `seed` as a track file in a hall drawn for it and the direction."""
    directory.mkdir(parents=True, exist_ok=True)
    name = f"gen-{seed}{'-reversed' if reverse else ''}"
    hall = Hall.randomized(np.random.default_rng([seed, int(reverse)])).to_dict()
    path = directory / f"{name}.json"
    if not path.is_file():
        write_layout(
            seed, path, hall, f"DAgger layout, seed {seed}", lambda s: random_layout(s, tight=True), reverse
        )
    return path


def reversed_file(track: str, directory: Path) -> Path:
    """A shipped track's file with its control points the other way round."""
    from edge.sim.track import TRACKS

    data = json.loads((TRACKS / f"{track}.json").read_text())
    data.update(name=f"{track}-reversed", control_points=data["control_points"][::-1])
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{track}-reversed.json"
    path.write_text(json.dumps(data, indent=2) + "\n")
    return path


def drive(model: Path, track_file: Path | str, laps: float, takeover_m: float = 0.0,
          record: Path | None = None, log: Path | None = None) -> dict:  # fmt: skip
    """One drive of `model` through the car's session on the simulated car at the training
    speed; with `takeover_m`, the expert beside it (and, with `record`, the drive recorded).
    What came of it."""
    from edge.sim.closed_loop import drive as sim_drive
    from runtime.config import load_config

    track = Track.load(track_file)
    settings = {
        "model.path": str(model), "camera.source": "sim", "sim.track": str(track_file), "sim.laps": laps,
        "speed.duty": TRAINING_DUTY, "sim.expert_takeover_m": takeover_m, "output.summary_s": 0,
        "output.record": str(record or ""),
    }  # fmt: skip
    config = load_config(None, settings)
    speed_m_s = TRAINING_DUTY * CarParameters().speed_per_duty_m_s
    max_steps = int(STEPS_PER_LAP * laps * track.length_m / speed_m_s * config.camera.fps)
    lines: list[str] = []
    outcome = sim_drive(config, max_steps=max_steps, say=lines.append)
    if log is not None:
        with log.open("a") as handle:
            handle.write("\n".join(lines) + "\n")
    report = outcome.report
    left, right = tightest_bends(track)
    return {
        "track": track.name, "laps": round(report.laps, 3), "crashed": report.crashed,
        "crash_fraction": None if report.crash_fraction is None else round(report.crash_fraction, 3),
        "lapped": report.laps >= laps - 1e-6 and not report.crashed, "frames": report.frames,
        "takeovers": report.takeovers, "expert_frames": report.expert_frames,
        "tightest_bend_m": {"left": round(left, 2), "right": round(right, 2)},
        "why_it_ended": outcome.result.reason,
    }  # fmt: skip


class Run:
    """A DAgger run in `out`: `dagger.json` holds what it started from, its settings and each
    round's results; each round's folder its model, drives, dataset, aggregate and training."""

    def __init__(self, out: Path, start: Path, base: Path, settings: DaggerSettings, say=print):
        self.out, self.start, self.base, self.settings, self.say = out, start, base, settings, say
        self.state_path = out / "dagger.json"

    def _state(self) -> dict:
        wanted = {"format": FORMAT, "start": str(self.start), "base_dataset": str(self.base),
                  "settings": asdict(self.settings)}  # fmt: skip
        if self.state_path.is_file():
            state = json.loads(self.state_path.read_text())
            if any(state.get(key) != wanted[key] for key in ("format", "start", "base_dataset")) or (
                _but_rounds(state.get("settings")) != _but_rounds(wanted["settings"])  # more rounds: go on
            ):
                raise DaggerError(
                    f"{self.out} holds a DAgger run from {state.get('start')} on {state.get('base_dataset')} "
                    f"with other settings ({state.get('settings')}); give another --out, or the same options"
                )
            state["settings"] = wanted["settings"]
            return state
        for path in (self.start, self.base / "manifest.json"):
            if not path.is_file():
                raise DaggerError(f"{path}: no such file")
        return {**wanted, "rounds": []}

    def _save(self, state: dict) -> None:
        partial = self.state_path.with_suffix(".partial")
        partial.write_text(json.dumps(state, indent=2) + "\n")
        partial.replace(self.state_path)

    def run(self) -> dict:
        self.out.mkdir(parents=True, exist_ok=True)
        state = self._state()
        self._save(state)
        model, checkpoint = self._start()
        for index in tqdm(range(self.settings.rounds), desc="DAgger rounds", unit="round"):
            folder = self.out / f"round-{index}"
            drives = self._drives(folder, model, index)
            dataset = self._dataset(folder)
            aggregate_dir = folder / "aggregate"
            from edge.data.build import aggregate

            aggregate(
                self.base, [self.out / f"round-{i}" / "dataset" for i in range(index + 1)], aggregate_dir
            )
            best, losses = self._train(folder, aggregate_dir, checkpoint)
            model, checkpoint = self._export(best, self.out / f"round-{index + 1}" / "model.onnx"), best
            summary = {"round": index, "model": str(folder / "model.onnx"), "drives": drives,
                       "dataset": _dataset_facts(dataset), "training": losses,
                       "next_model": str(model)}  # fmt: skip
            state["rounds"] = [r for r in state["rounds"] if r["round"] != index] + [summary]
            self._save(state)
            write_report(state, self.out)
        shutil.copyfile(model, self.out / "model.onnx")
        self.say(f"edge-dagger: the model after {self.settings.rounds} rounds: {self.out / 'model.onnx'}")
        return state

    def _start(self) -> tuple[Path, Path]:
        """Round 0's model and the checkpoint training goes on from: the start model's own
        weights (rebuilt from the exported file, or the checkpoint given)."""
        folder = self.out / "round-0"
        folder.mkdir(parents=True, exist_ok=True)
        model, checkpoint = folder / "model.onnx", folder / "start.pt"
        if self.start.suffix == ".onnx":
            from export.onnx_export import checkpoint_from_model

            if not checkpoint.is_file():
                checkpoint_from_model(self.start, checkpoint)
            if not model.is_file():
                shutil.copyfile(self.start, model)
        else:
            if not checkpoint.is_file():
                shutil.copyfile(self.start, checkpoint)
            if not model.is_file():
                self._export(checkpoint, model)
        return model, checkpoint

    def _drives(self, folder: Path, model: Path, index: int) -> list[dict]:
        """The round's drives, each kept once done (`drives/NAME.json`); one cut short is driven again."""
        settings, results = self.settings, []
        seeds = round_layouts(index, settings.layouts, settings.seed)
        wanted = [(seed, reverse) for seed in seeds for reverse in (False, True)]
        for seed, reverse in tqdm(wanted, desc=f"round {index} drives", unit="drive", leave=False):
            track_file = layout_file(seed, reverse, folder / "layouts")
            done = folder / "drives" / f"{track_file.stem}.json"
            if not done.is_file():
                if (folder / "dataset" / "manifest.json").is_file():
                    raise DaggerError(f"{folder}: its dataset was built without {done.name}; remove {folder}")
                record = folder / "episodes" / track_file.stem
                shutil.rmtree(record, ignore_errors=True)  # a drive cut short starts again
                result = drive(
                    model, track_file, settings.laps, settings.takeover_m, record, folder / "drives.log"
                )
                done.parent.mkdir(parents=True, exist_ok=True)
                done.write_text(json.dumps(result, indent=2) + "\n")
            results.append(json.loads(done.read_text()))
        return results

    def _dataset(self, folder: Path) -> Path:
        """The round's drives as a dataset of the base's frames (downscale, filter, alignment);
        its recordings are then removed unless `keep_episodes`."""
        from edge.data.build import build_dataset
        from edge.data.formats.episode import episode_recording

        dataset = folder / "dataset"
        manifest = dataset / "manifest.json"
        if not (manifest.is_file() and json.loads(manifest.read_text()).get("complete")):
            spec = json.loads((self.base / "manifest.json").read_text())["recordings"][0]["frame_spec"]
            episodes = sorted(path.parent for path in (folder / "episodes").glob("*/*/episode.json"))
            build_dataset(
                [episode_recording(path) for path in episodes], dataset, spec["downscale"], spec["filter"],
                spec.get("depth_align_at", "camera"), self.settings.correction_weight,
            )  # fmt: skip
        if not self.settings.keep_episodes:
            shutil.rmtree(folder / "episodes", ignore_errors=True)
        return dataset

    def _train(self, folder: Path, dataset: Path, checkpoint: Path) -> tuple[Path, dict]:
        """Training from `checkpoint` on the aggregate, with the start model's recipe and
        DAgger's budget; kept once done."""
        from edge.models.checkpoint import load_checkpoint
        from edge.train.trainer import TrainSettings, train

        run_dir, settings = folder / "train", self.settings
        best = run_dir / "best.pt"
        if not (run_dir / "done").is_file():
            recipe = load_checkpoint(checkpoint).facts.get("training", {})
            recipe = recipe.get(
                "training", recipe
            )  # a rebuilt checkpoint keeps the run's facts one level down
            known = {field.name for field in dataclasses.fields(TrainSettings)}
            train_settings = dataclasses.replace(
                TrainSettings(**{key: value for key, value in recipe.items() if key in known}),
                init_from=str(checkpoint), learning_rate=settings.learning_rate, epochs=settings.epochs,
                patience=settings.patience, max_train_windows=settings.max_train_windows, device="cpu",
            )  # fmt: skip
            train(dataset, run_dir, train_settings, resume=(run_dir / "last.pt").is_file())
            (run_dir / "done").touch()
        facts = load_checkpoint(best).facts
        return best, {key: facts.get(key) for key in ("epoch", "train_loss", "val_loss", "test_loss")}

    def _export(self, checkpoint: Path, model: Path) -> Path:
        from export.onnx_export import export_checkpoint

        if not model.is_file():
            model.parent.mkdir(parents=True, exist_ok=True)
            export_checkpoint(checkpoint, model)
        return model


def _but_rounds(settings: dict | None) -> dict:
    return {key: value for key, value in (settings or {}).items() if key != "rounds"}


def _dataset_facts(dataset: Path) -> dict:
    manifest = json.loads((dataset / "manifest.json").read_text())
    recordings = manifest["recordings"]
    return {"recordings": len(recordings), "frames": sum(r["frames"] for r in recordings),
            "takeovers": sum(r.get("takeovers", 0) for r in recordings)}  # fmt: skip


def write_report(state: dict, out: Path) -> Path:
    """`report.md` (and its table alone, `rounds.md`) and `dagger.png`: per round, how far the
    model drove before the expert had to take the wheel, and how often it did."""
    lines = [
        f"# DAgger from {state['start']}", "",
        f"Base dataset {state['base_dataset']}; settings: {json.dumps(state['settings'])}.", "",
        "| round | drives | lapped without the expert | takeovers per lap | expert's share of frames | "
        "val loss after | test loss after |",
        "|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    shares = []
    for summary in sorted(state["rounds"], key=lambda r: r["round"]):
        drives = summary["drives"]
        laps = sum(d["laps"] for d in drives) or 1.0
        clean = sum(d["lapped"] and not d["takeovers"] for d in drives)
        share = sum(d["expert_frames"] for d in drives) / max(sum(d["frames"] for d in drives), 1)
        shares.append(share)
        training = summary["training"]
        lines.append(
            f"| {summary['round']} | {len(drives)} | {clean} of {len(drives)} | "
            f"{sum(d['takeovers'] for d in drives) / laps:.2f} | {100 * share:.1f} % | "
            f"{training.get('val_loss') or math.nan:.5f} | {training.get('test_loss') or math.nan:.5f} |"
        )
    (out / "report.md").write_text("\n".join(lines) + "\n")
    (out / "rounds.md").write_text("\n".join(lines[4:]) + "\n")  # the table alone, for the docs
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(5, 3))
    axis.plot(range(len(shares)), [100 * s for s in shares], marker="o")
    axis.set_xlabel("round (the model that drove)")
    axis.set_ylabel("frames the expert drove (%)")
    axis.set_title("DAgger: how much the expert had to take over")
    axis.set_xticks(range(len(shares)))
    figure.tight_layout()
    figure.savefig(out / "dagger.png", dpi=110)
    plt.close(figure)
    return out / "report.md"


def compare(models: list[Path], out: Path, laps: float = 2.0, count: int = 8) -> list[dict]:
    """Each model, no expert, on DAgger's validation layouts and the study's test layout, both
    ways round; kept in `compare.json` as drives finish (a comparison cut short goes on)."""
    out.mkdir(parents=True, exist_ok=True)
    results_path = out / "compare.json"
    rows = json.loads(results_path.read_text()) if results_path.is_file() else []
    done = {(row["model"], row["track"]) for row in rows}
    tracks = [
        layout_file(seed, reverse, out / "layouts")
        for seed in validation_layouts(count)
        for reverse in (False, True)
    ]
    tracks += ["test-hall", reversed_file("test-hall", out / "layouts")]
    wanted = [(model, track) for track in tracks for model in models]
    for model, track in tqdm(wanted, desc="compare", unit="drive"):
        name = Track.load(track).name
        if (str(model), name) in done:
            continue
        rows.append({"model": str(model), **drive(model, track, laps, log=out / "compare.log")})
        results_path.write_text(json.dumps(rows, indent=2) + "\n")
    write_comparison(rows, out)
    return rows


def _outcome(run: dict | None) -> str:
    if run is None:
        return ""
    if run["lapped"]:
        return "lapped"
    return f"{run['laps']:.2f} laps, crashed at {100 * (run['crash_fraction'] or 0):.0f} %"


def write_comparison(rows: list[dict], out: Path) -> Path:
    """`compare.md`: a row per layout, a column per model (laps driven, where it crashed), the
    k of n each model lapped with the spread, and the layouts only one model laps."""
    from edge.analysis.evidence import wilson

    models = list(dict.fromkeys(row["model"] for row in rows))
    tracks = list(dict.fromkeys(row["track"] for row in rows))
    cell = {(row["model"], row["track"]): row for row in rows}
    names = [Path(model).parent.name + "/" + Path(model).name for model in models]
    lines = ["| layout | tightest bend L/R (m) | " + " | ".join(names) + " |",
             "|---|---|" + "---|" * len(models)]  # fmt: skip
    for track in tracks:
        some = next(row for row in rows if row["track"] == track)
        bends = f"{some['tightest_bend_m']['left']:.2f} / {some['tightest_bend_m']['right']:.2f}"
        runs = [cell.get((model, track)) for model in models]
        shown = [_outcome(run) for run in runs]
        lines.append(f"| {track} | {bends} | " + " | ".join(shown) + " |")
    lines += ["", "| model | layouts lapped | 95 % interval |", "|---|---|---|"]
    for model, name in zip(models, names, strict=True):
        mine = [row for row in rows if row["model"] == model]
        k, n = sum(row["lapped"] for row in mine), len(mine)
        low, high = wilson(k, n)
        lines.append(f"| {name} | {k} of {n} | {100 * low:.0f}–{100 * high:.0f} % |")
    for model, name in zip(models, names, strict=True):
        lapped = {name: {t for t in tracks if (cell.get((name, t)) or {}).get("lapped")} for name in models}
        others = set().union(*(lapped[other] for other in models if other != model))
        only = [track for track in tracks if track in lapped[model] - others]
        lines.append(f"\nOnly {name} laps: {', '.join(only) or 'none'}.")
    (out / "compare.md").write_text("\n".join(lines) + "\n")
    return out / "compare.md"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="edge-dagger", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    run = commands.add_parser("run", help="N rounds of DAgger from a model (resumable)")
    run.add_argument(
        "--model", type=Path, required=True, help="the start: an exported .onnx (fp32) or a checkpoint"
    )
    run.add_argument(
        "--dataset", type=Path, required=True, help="the dataset it was trained on (edge-data build)"
    )
    run.add_argument("--out", type=Path, required=True, help="the run's folder; the same again resumes it")
    defaults = DaggerSettings()
    for field in dataclasses.fields(DaggerSettings):
        flag = "--" + field.name.replace("_", "-")
        if field.type == "bool":
            run.add_argument(flag, action="store_true")
        else:
            run.add_argument(
                flag, type=type(getattr(defaults, field.name)), default=getattr(defaults, field.name)
            )
    versus = commands.add_parser("compare", help="models on DAgger's validation layouts and the test layout")
    versus.add_argument("models", type=Path, nargs="+")
    versus.add_argument("--out", type=Path, required=True)
    versus.add_argument("--laps", type=float, default=2.0)
    versus.add_argument("--layouts", type=int, default=8, help="validation layouts (each both ways)")
    args = parser.parse_args(argv)
    try:
        if args.command == "run":
            settings = DaggerSettings(
                **{f.name: getattr(args, f.name) for f in dataclasses.fields(DaggerSettings)}
            )
            Run(args.out, args.model, args.dataset, settings).run()
        else:
            for model in args.models:
                if not model.is_file():
                    raise DaggerError(f"{model}: no such model")
            compare(args.models, args.out, args.laps, args.layouts)
            print((args.out / "compare.md").read_text())
    except EdgeError as error:
        print(f"edge-dagger: error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
