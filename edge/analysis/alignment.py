"""Depth aligned to color by the camera (librealsense's rs.align at camera resolution, then
downscaled) against aligned by the model's graph at model resolution (`depth_align_at =
"model"`): one architecture trained on each dataset of the same drives, compared open loop and
closed loop. Two protocols: three seeds each at the open-loop sweep's (`compare`: two sweeps and
a study of the models named `camera-sN` and `model-sN`, scripts/align-compare.sh), or one model
each at the study's recipe (`compare_runs`: two checkpoints, each driven in its own study)."""

from __future__ import annotations

import json
import statistics
from pathlib import Path

from edge.analysis.conditions import CONDITIONS

WAYS = {"camera": "aligned by the camera, then downscaled", "model": "aligned at model resolution"}


def _test_mse(sweep: Path, architecture: str) -> dict[int, float]:
    """Test MSE ×10⁻³ of each seed's run of `architecture` in a sweep's open-loop.json."""
    runs = json.loads((sweep / "open-loop.json").read_text())["runs"]
    return {run["seed"]: 1e3 * run["test_loss"] for run in runs if run["architecture"] == architecture}


def _spread(values: list[float]) -> str:
    if not values:
        return "—"
    if len(values) == 1:
        return f"{values[0]:.2f}"
    return f"{statistics.mean(values):.2f} ± {statistics.stdev(values):.2f}"


def compare(camera_sweep: Path, model_sweep: Path, study: Path, architecture: str = "early-lstm") -> str:
    """The comparison as markdown: open loop per seed, then each closed-loop drive."""
    mse = {"camera": _test_mse(camera_sweep, architecture), "model": _test_mse(model_sweep, architecture)}
    seeds = sorted(set(mse["camera"]) | set(mse["model"]))
    lines = [
        f"{architecture.upper()}, the same drives, depth {WAYS['camera']} or {WAYS['model']}.",
        "",
        "Open loop, test MSE ×10⁻³ (the open-loop sweep's protocol, each seed its own split):",
        "",
        "| depth | " + " | ".join(f"seed {seed}" for seed in seeds) + " | mean ± sd |",
        "|---|" + "---:|" * (len(seeds) + 1),
    ]
    for way, label in WAYS.items():
        cells = [f"{mse[way][seed]:.2f}" if seed in mse[way] else "—" for seed in seeds]
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {_spread(list(mse[way].values()))} |")
    runs = json.loads(study.read_text()) if study.is_file() else []  # the study's rows, one per drive
    order = [name for name, _, _ in CONDITIONS]  # the study's order: clean, then the unseen layouts
    conditions = sorted(
        {run["condition"] for run in runs}, key=lambda c: order.index(c) if c in order else len(order)
    )
    lines += [
        "",
        "Closed loop, laps completed (of the laps asked; ✗ where it crashed):",
        "",
        "| depth | seed | " + " | ".join(conditions) + " |",
        "|---|---:|" + "---|" * len(conditions),
    ]
    by = {(run["model"], run["condition"]): run for run in runs}
    for way, label in WAYS.items():
        for seed in seeds:
            cells = []
            for condition in conditions:
                run = by.get((f"{way}-s{seed}", condition))
                cells.append(
                    "—"
                    if run is None
                    else f"{run['laps']:.2f} of {run['laps_target']:g}" + (" ✗" if run["crashed"] else "")
                )
            lines.append(f"| {label} | {seed} | " + " | ".join(cells) + " |")
    missing = sum(1 for way in WAYS for seed in seeds for c in conditions if (f"{way}-s{seed}", c) not in by)
    if missing:
        lines += ["", f"{missing} drives have not run yet (— above)."]
    return "\n".join(lines) + "\n"


def _study_rows(study: Path, name: str) -> dict[str, dict]:
    """The drives of the model `name` in a study.json, by condition."""
    rows = json.loads(study.read_text()) if study.is_file() else []
    return {row["condition"]: row for row in rows if row["model"] == name}


def _passed(row: dict) -> bool:
    """The study's rule: every lap asked, without a crash."""
    return not row["crashed"] and row["laps"] >= row["laps_target"] - 1e-6


def compare_runs(camera: tuple[Path, Path], model: tuple[Path, Path]) -> str:
    """The comparison of two trained models as markdown, each given as (best.pt, study.json of
    its drives): open loop from the checkpoints (their test recordings must be the same), then
    closed loop condition by condition."""
    from edge.analysis.study import model_name
    from edge.models.checkpoint import load_checkpoint

    facts = {
        way: load_checkpoint(checkpoint).facts
        for way, (checkpoint, _) in (("camera", camera), ("model", model))
    }
    architecture = facts["camera"].get("training", {}).get("architecture", "?")
    same_test = facts["camera"].get("split", {}).get("test") == facts["model"].get("split", {}).get("test")
    lines = [
        f"{architecture.upper()} at the study's recipe, the same drives, depth {WAYS['camera']} "
        f"or {WAYS['model']}: one model each, driven through the study's conditions.",
        "",
        "Open loop, MSE ×10⁻³ (rad²) of the best epoch"
        + (", on the same test recordings:" if same_test else " (**the test recordings differ**):"),
        "",
        "| depth | checkpoint | best epoch | validation | test |",
        "|---|---|---:|---:|---:|",
    ]
    for way, (checkpoint, _) in (("camera", camera), ("model", model)):
        fact = facts[way]
        lines.append(
            f"| {WAYS[way]} | {checkpoint} | {fact.get('epoch', '—')} | {1e3 * fact['val_loss']:.2f} "
            f"| {1e3 * fact['test_loss']:.2f} |"
        )
    rows = {
        way: _study_rows(study, model_name(checkpoint))
        for way, (checkpoint, study) in (("camera", camera), ("model", model))
    }
    # The study's order: its conditions, then the others (unseen layouts, drops curve) as driven.
    order = [name for name, _, _ in CONDITIONS]
    conditions = list(dict.fromkeys([*rows["camera"], *rows["model"]]))
    conditions.sort(key=lambda c: order.index(c) if c in order else len(order))

    def cell(row: dict | None) -> str:
        if row is None:
            return "—"
        return f"{row['laps']:.2f} of {row['laps_target']:g}" + (" ✗" if row["crashed"] else "")

    lines += [
        "",
        "Closed loop, laps completed (of the laps asked; ✗ where it crashed):",
        "",
        f"| condition | {WAYS['camera']} | {WAYS['model']} |",
        "|---|---|---|",
        *(f"| {c} | {cell(rows['camera'].get(c))} | {cell(rows['model'].get(c))} |" for c in conditions),
        "",
    ]
    # (Latency is edge-bench's to tell: the simulator draws aligned depth for free, where the car
    # pays librealsense's rs.align.)
    for way in WAYS:
        driven = list(rows[way].values())
        lines.append(f"- {WAYS[way]}: passed {sum(map(_passed, driven))} of {len(driven)} drives")
    missing = sum(1 for way in WAYS for c in conditions if c not in rows[way])
    if missing:
        lines += ["", f"{missing} drives have not run yet (— above)."]
    return "\n".join(lines) + "\n"
