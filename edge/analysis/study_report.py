"""The closed-loop study's rows (`Run`: one drive) and what is made of them: the outcome table
beside the paper's, the report with its per-run table and crash maps, the drops curve."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from edge.analysis.conditions import PAPER_DELIVERED_FPS, paper_outcome
from edge.analysis.evidence import architecture_of, delay_note, seed_rows, verdicts


@dataclass
class Run:
    model: str
    condition: str
    track: str
    laps: float
    crashed: bool
    crash_fraction: float | None
    lap_times_s: list[float]
    mean_change_rad: float
    e2e_p50_ms: float | None
    e2e_p99_ms: float | None
    plot: str
    laps_target: float
    # Loop steps without throttle (arming at the start, after a stall, a watchdog stop or a
    # reconnect) and stalls: where the car lost time other than by steering.
    unarmed_steps: int | None = None
    stalls: int | None = None
    wall_s: float | None = None  # what the drive took on this machine (rendering included)
    # The driven model's weights (sha256 of its ONNX initializers): a study continued with a
    # model trained again keeps this row only if the weights came out the same.
    weights: str | None = None


def write_report(out: Path, runs, names, conditions, laps: float, figures, expected: int, curve=None) -> Path:
    """report.md, table.md (a row per condition, a column per model) and verdicts.md (k of n
    per architecture over its seeds and per group of conditions) from the runs so far;
    `expected`: how many the study has."""
    report = out / "report.md"
    report.write_text(_markdown(runs, names, conditions, laps, figures, curve, expected, evidence(out, runs)))
    (out / "table.md").write_text("\n".join(outcome_table(runs, names, conditions, laps)) + "\n")
    (out / "verdicts.md").write_text("\n".join(verdicts(runs, _architectures(names))) + "\n")
    return report


def _architectures(names: list[str]) -> list[str]:
    return list(dict.fromkeys(architecture_of(name)[0] for name in names))


def test_losses(out: Path, names) -> dict[str, float]:
    """Each model's test MSE, from the training facts of its export in the study's directory."""
    from edge.metadata import MetadataError, read_metadata

    losses = {}
    for name in names:
        try:
            loss = read_metadata(out / f"{name}.onnx").training.get("test_loss")
        except (MetadataError, OSError):
            continue
        if isinstance(loss, float):
            losses[name] = loss
    return losses


def evidence(out: Path, runs) -> list[str]:
    """The report's verdicts: k of n per architecture and group, each seed's test MSE and pass
    rate, the rank correlation between them, what the conditions assume of the car's delay and
    where the declared out-of-distribution family comes from."""
    from edge.analysis.conditions import OOD_FAMILY, OOD_FAMILY_SHA256

    names = list(dict.fromkeys(run.model for run in runs))
    rows, correlation = seed_rows(runs, test_losses(out, names))
    return [
        "## The verdicts: drives passed, k of n (95 % Wilson interval), per architecture over its seeds",
        "",
        *verdicts(runs, _architectures(names)),
        "",
        delay_note(),
        f"The declared out-of-distribution family ({OOD_FAMILY.name}, sha256 {OOD_FAMILY_SHA256[:16]}…) was "
        "written down before any of the study's results were seen (committed as its first seed-0 trainings "
        "began; the training data did not change after); the dark hall lies inside the training "
        "halls' range since they were widened, and is reported as such.",
        "",
        "## Each seed: its test MSE and its drives",
        "",
        *rows,
        "",
        correlation,
        "",
    ]


def drops_curve(runs: list[Run], out: Path) -> Path | None:
    """Laps completed against the frames delivered per second, a line per model, from the
    clean runs (30 fps) and every drops condition on the test layout, for the models driven at
    three rates or more; None when there is none."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves: dict[str, list[tuple[float, float]]] = {}
    for run in runs:
        fps = 30.0 if run.condition == "clean" else _drops_fps(run.condition)
        if fps is not None and run.track == "test-hall":
            curves.setdefault(run.model, []).append((fps, run.laps))
    curves = {model: points for model, points in curves.items() if len(points) >= 3}
    if not curves:
        return None
    figure, axis = plt.subplots(figsize=(6, 4))
    for model, points in curves.items():
        points.sort()
        axis.plot(*zip(*points, strict=True), marker="o", label=model)
    axis.axvline(PAPER_DELIVERED_FPS, color="0.6", linestyle=":", label="the paper's 23 of 30")
    axis.set_xlabel("frames delivered per second (of 30)")
    axis.set_ylabel("laps completed")
    axis.set_title("Frame drops: laps before a crash")
    axis.legend(fontsize=8)
    figure.tight_layout()
    path = out / "drops-curve.png"
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


def _drops_fps(condition: str) -> float | None:
    if not condition.startswith("drops ("):
        return None
    return float(condition[len("drops (") :].split(" ")[0])


def _cell(run: Run, laps: float) -> str:
    if run.crashed:
        return f"crash at {run.laps:.2f} laps ({100 * (run.crash_fraction or 0):.0f}% into the lap)"
    return f"**passed** ({laps:g} laps)" if run.laps >= laps - 1e-6 else f"{run.laps:.2f} laps (time out)"


def outcome_table(runs: list[Run], names: list[str], conditions: list[str], laps: float) -> list[str]:
    """The study's table: a row per condition, a column per model, the paper's outcome beside
    ours where it reports one (also written alone as `table.md`, for the README)."""
    by = {(run.model, run.condition): run for run in runs}
    lines = ["| condition | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for condition in conditions:
        cells = []
        for name in names:
            cell = _cell(by[(name, condition)], laps) if (name, condition) in by else "—"
            paper = paper_outcome(architecture_of(name.removesuffix("-int8"))[0], condition)
            cells.append(f"{cell} ({paper})" if paper else cell)
        lines.append(f"| {condition} | " + " | ".join(cells) + " |")
    return lines


def _markdown(
    runs: list[Run],
    names: list[str],
    conditions: list[str],
    laps: float,
    figures: list[Path],
    curve: Path | None = None,
    expected: int | None = None,
    verdict_lines: list[str] | None = None,
) -> str:
    walls = [run.wall_s for run in runs if run.wall_s is not None]
    finished = f"{len(runs)} of {expected} drives finished" if expected else f"{len(runs)} drives"
    if expected and len(runs) < expected:
        finished += " (— : not yet driven; the same command continues the study)"
    if walls:
        finished += f"; {sum(walls) / 3600:.2f} h of drive time (rendering included) on this machine"
    lines = [
        "# Closed-loop study in the simulator",
        "",
        f"Each model drives {laps:g} laps per condition through `edge-run --sim`: the exported model, "
        "the real loop and serial bytes. A cell is **passed** (all laps without a crash), or where "
        "the car crashed; in brackets what the paper reports for that model on the real car (5 laps "
        "to pass), where it reports anything.",
        "",
        finished + ".",
        "",
        *(verdict_lines or []),
        "## Every drive",
        "",
        *outcome_table(runs, names, conditions, laps),
    ]
    lines += [
        "",
        "## Smoothness, latency and lost time (every run)",
        "",
        "| model | condition | mean \\|Δ steering\\| (rad) | e2e p50 (ms) | e2e p99 (ms) | lap times (s) "
        "| steps without throttle | stalls |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for run in runs:
        p50 = f"{run.e2e_p50_ms:.1f}" if run.e2e_p50_ms is not None else "—"
        p99 = f"{run.e2e_p99_ms:.1f}" if run.e2e_p99_ms is not None else "—"
        times = ", ".join(f"{t:.1f}" for t in run.lap_times_s) or "—"
        unarmed = "—" if run.unarmed_steps is None else str(run.unarmed_steps)
        stalls = "—" if run.stalls is None else str(run.stalls)
        lines.append(
            f"| {run.model} | {run.condition} | {run.mean_change_rad:.4f} | {p50} | {p99} | {times} "
            f"| {unarmed} | {stalls} |"
        )
    if curve is not None:
        lines += ["", "## Frame drops: laps against frames delivered", "", f"![drops curve]({curve.name})"]
    lines += ["", "## Crash maps", ""]
    for run in runs:
        lines.append(f"- {run.model}, {run.condition}: ![{run.model} {run.condition}]({run.plot})")
    if figures:
        lines += [
            "",
            "## Attention (VisualBackProp): frame | clean | noise 0.2, at four places on the lap",
            "",
        ]
        lines += [f"![{figure.stem}]({figure.name})" for figure in figures]
    return "\n".join(lines) + "\n"
