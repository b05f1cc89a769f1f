"""Noise until each model fails: `python -m edge.analysis noise-to-failure MODEL… --out STUDY`.

The paper's noise (Gaussian, at the model's input: edge.input_noise), clipped to the valid range
and unclipped, on the test layout at the study's pass rule, variance after variance past the
paper's 0.1 / 0.2 / 0.3 (0.5, 1, 2, 4, 8, 16) until the model fails: its failing variance, per
model and seed. Drives the study already has (its `noise V` conditions, in STUDY/study.json) are
not driven again; the new ones are kept in STUDY/noise-to-failure.json, so it resumes. The plot
has a point per seed, by architecture.
"""

from __future__ import annotations

import json
from pathlib import Path

from edge.analysis.evidence import architecture_of, passed
from edge.analysis.study import drive_row, finished_runs, study_models
from edge.analysis.study_report import Run

VARIANCES = (0.1, 0.2, 0.3, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0)


def condition_name(variance: float, clip: bool) -> str:
    """The study's own name for the condition (edge.analysis.conditions)."""
    return f"noise {variance:g}" + ("" if clip else " unclipped")


def noise_to_failure(checkpoints: list[Path], out: Path, laps: float = 5.0, variances=VARIANCES) -> dict:
    """{model: {"clipped": variance or None, "unclipped": …}}: the smallest variance at which
    each model failed (None: it passed every one); writes noise-to-failure.json and .png."""
    out = out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    store = out / "noise-to-failure.json"
    kept = (
        {(r["model"], r["condition"]): Run(**r) for r in json.loads(store.read_text())}
        if store.exists()
        else {}
    )
    done = {**finished_runs(out, laps), **kept}
    results: dict[str, dict] = {}
    for name, onnx in study_models(checkpoints, out):
        results[name] = {}
        for clip in (True, False):
            results[name]["clipped" if clip else "unclipped"] = None
            for variance in variances:
                condition = condition_name(variance, clip)
                run = done.get((name, condition))
                if run is None:
                    overrides = {"sim.noise_variance": variance, "sim.noise_clip": clip}
                    run = drive_row(onnx, name, condition, "test-hall", laps, None, overrides, out)
                    kept[(name, condition)] = run
                    store.write_text(json.dumps([r.__dict__ for r in kept.values()], indent=2))
                if not passed(run):
                    results[name]["clipped" if clip else "unclipped"] = variance
                    break
    (out / "noise-to-failure-results.json").write_text(json.dumps(results, indent=2) + "\n")
    plot(results, out / "noise-to-failure.png", max(variances))
    return results


def plot(results: dict[str, dict], path: Path, most: float) -> Path:
    """A point per model and seed at the variance it failed at (log scale), clipped and
    unclipped side by side; ▲ above the top line: it passed every variance."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    architectures = list(dict.fromkeys(architecture_of(name)[0] for name in results))
    figure, axis = plt.subplots(figsize=(max(6, 1.1 * len(architectures) + 2), 4.2))
    for offset, (kind, marker) in enumerate((("clipped", "o"), ("unclipped", "s"))):
        for name, found in results.items():
            x = architectures.index(architecture_of(name)[0]) + (offset - 0.5) * 0.25
            variance = found[kind]
            failed = variance is not None
            axis.plot(x, variance if failed else most * 1.5, marker if failed else "^", color=f"C{offset}",
                      label=kind)  # fmt: skip
    handles, labels = axis.get_legend_handles_labels()
    unique = dict(zip(labels, handles, strict=True))
    axis.legend(unique.values(), unique.keys(), fontsize=8, loc="lower right")
    axis.axhline(0.3, color="0.6", linestyle=":", linewidth=1)
    axis.text(len(architectures) - 0.5, 0.32, "the paper's largest, 0.3", fontsize=7, ha="right", color="0.4")
    axis.set_yscale("log")
    axis.set_xticks(range(len(architectures)), architectures, rotation=20)
    axis.set_ylabel("noise variance at which it failed")
    axis.set_title(f"The paper's input noise until each seed fails (test layout; ▲: never, up to {most:g})")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path
