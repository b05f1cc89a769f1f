"""Depth aligned to color by the camera (librealsense's rs.align at camera resolution, then
downscaled) against aligned by the model's graph at model resolution (`depth_align_at =
"model"`): one architecture trained on each dataset of the same drives (scripts/align-compare.sh),
compared open loop (each sweep's test MSE per seed) and closed loop (the study's drives of the
models named `camera-sN` and `model-sN`)."""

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
