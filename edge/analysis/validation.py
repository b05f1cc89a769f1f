"""Validation layouts: choosing between trained models by how they drive, without the test layouts.

    python -m edge.analysis validate runs/a/best.pt runs/b/best.pt --out out/validation [--laps 1]

Open-loop losses say little about closed loop (seeds of one recipe lap from 3 to 15 of 16
conditions, results/filters/comparison.md), so a choice between runs is made by driving them. Not
on test-hall or the unseen layouts (that would tune to the test), but on layouts of their own:
procedural layouts of `VALIDATION_SEEDS` (neither the training seeds, 1000 up, nor the unseen
layouts', 1-3), each in a hall of its own, fixed (green, red, grey and purple pipes on tiles, a
dark floor, carpet and a plain floor, with their own light and exposure; not among the training
drives' draws, though `Hall.randomized` now reaches such colours), written under OUT. Each model
drives each layout through edge-run's own session at its training duty; the one with the most
laps wins (then the fewest crashes, then the first given). Writes `validation.md` and prints the
winner.
"""

from __future__ import annotations

from pathlib import Path

VALIDATION_SEEDS = (700, 701, 702, 703)
VALIDATION_HALLS = (
    {"preset": "paper", "pipe_rgb": [0.2, 0.6, 0.25], "floor": "tiles", "ambient": 0.3, "diffuse": 0.7},
    {"preset": "paper", "pipe_rgb": [0.6, 0.15, 0.15], "floor": "linoleum", "floor_shade": 0.6},
    {"preset": "paper", "pipe_rgb": [0.4, 0.4, 0.42], "floor": "carpet", "exposure": 0.7},
    {"preset": "paper", "pipe_rgb": [0.55, 0.35, 0.6], "floor": "plain", "light_direction": [0.5, -0.6, 0.6]},
)


def validation_tracks(out: Path) -> list[Path]:
    """The validation layouts as track files under `out` (written once)."""
    from edge.sim.layouts import write_layout

    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for seed, hall in zip(VALIDATION_SEEDS, VALIDATION_HALLS, strict=True):
        path = out / f"validation-{seed}.json"
        if not path.exists():
            write_layout(seed, path, hall, f"Validation layout, seed {seed}, in a hall unlike training's")
        paths.append(path)
    return paths


def validate(checkpoints: list[Path], out: Path, laps: float = 1.0) -> Path:
    """Drives every checkpoint on every validation layout; returns the winner's checkpoint."""
    from edge.analysis.study import drive_model, study_models

    out = out.resolve()
    tracks = validation_tracks(out / "tracks")
    models = study_models(checkpoints, out)
    rows: dict[str, list] = {}
    for name, onnx in models:
        for track in tracks:
            outcome, _ = drive_model(onnx, str(track), laps, None, {}, out / f"{name}-{track.stem}.png")
            rows.setdefault(name, []).append(outcome.report)
    # Laps count up to the target: a drive that stops a hair past the line does not beat one
    # that stops on it (ties go to the first model given).
    score = {
        name: (round(sum(min(r.laps, laps) for r in reports), 6), -sum(r.crashed for r in reports))
        for name, reports in rows.items()
    }
    order = [name for name, _ in models]
    winner = max(order, key=lambda name: (score[name], -order.index(name)))
    lines = [
        f"# Validation: {laps:g} lap(s) on each of {len(tracks)} validation layouts",
        "",
        "| model | " + " | ".join(track.stem for track in tracks) + " | laps in all |",
        "|---|" + "---|" * (len(tracks) + 1),
    ]
    for name, reports in rows.items():
        cells = [f"crash at {r.laps:.2f}" if r.crashed else f"{r.laps:.2f}" for r in reports]
        mark = " **(chosen)**" if name == winner else ""
        lines.append(f"| {name}{mark} | " + " | ".join(cells) + f" | {score[name][0]:.2f} |")
    (out / "validation.md").write_text("\n".join(lines) + "\n")
    return checkpoints[order.index(winner)]
