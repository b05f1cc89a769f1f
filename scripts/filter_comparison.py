"""Lanczos against the area filter, from runs already made: open loop (each run's validation
and test MSE), closed loop (a study of the same runs), latency (an edge-bench run with the
`area filter` setting). Writes comparison.md and comparison.png into --out.

Usage: python scripts/filter_comparison.py --runs out/filters --study out/filters/study \
           --bench out/bench-filters/results.json --out results/filters
(`--runs`: a directory of run directories named FILTER-sSEED, as scripts/filters.sh makes.)
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

RUN = re.compile(r"^(?P<filter>[a-z]+)-s(?P<seed>\d+)$")


def open_loop(runs: Path) -> list[dict]:
    from edge.models import load_checkpoint

    rows = []
    for run in sorted(runs.iterdir()):
        match = RUN.match(run.name)
        if match and (run / "best.pt").is_file():
            facts = load_checkpoint(run / "best.pt").facts
            losses = {"val": facts["val_loss"], "test": facts["test_loss"]}
            rows.append({"run": run.name, **match.groupdict(), **losses})
    return rows


def latency(bench: Path) -> dict[str, dict]:
    """Per filter: the preprocessing alone and the step, from edge-bench's records."""
    out = {}
    for record in json.loads(bench.read_text()):
        if "preprocess" not in record or record["model"] != "early-lstm":
            continue
        # (records from before edge-bench wrote the filter are told by the setting's name)
        name = record.get("filter") or ("area" if record["setting"].endswith("area filter") else "lanczos")
        out[name] = {
            "preprocess_p50": record["preprocess"]["step_ms"]["p50"],
            "e2e_p50": record["memory"]["total_ms"]["p50"],
            "e2e_p99": record["memory"]["total_ms"]["p99"],
        }
    return out


def passed(run: dict) -> bool:
    """The laps asked for, completed (a crash after the line, in the next lap, still counts)."""
    return run["laps"] >= run["laps_target"] - 1e-3


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=Path, required=True)
    parser.add_argument("--study", type=Path, required=True)
    parser.add_argument("--bench", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    runs, times = open_loop(args.runs), latency(args.bench)
    drives = json.loads((args.study / "study.json").read_text())
    filters = ["lanczos", "area"]
    models = [r["run"] for f in filters for r in runs if r["filter"] == f]
    lines = ["| | " + " | ".join(filters) + " |", "|---|---:|---:|"]
    for key, label in (("preprocess_p50", "preprocessing alone p50 (ms)"), ("e2e_p50", "step e2e p50 (ms)"),
                       ("e2e_p99", "step e2e p99 (ms)")):  # fmt: skip
        lines.append(f"| {label} | " + " | ".join(f"{times[f][key]:.2f}" for f in filters) + " |")
    for key, label in (("val", "validation MSE ×10⁻³"), ("test", "test MSE ×10⁻³")):
        cells = []
        for f in filters:
            values = np.array([r[key] for r in runs if r["filter"] == f]) * 1e3
            seeds = ", ".join(f"{v:.2f}" for v in values)
            cells.append(f"{values.mean():.2f} ± {values.std(ddof=1):.2f} ({seeds})")
        lines.append(f"| {label}, mean ± std over seeds | " + " | ".join(cells) + " |")
    conditions = list(dict.fromkeys(d["condition"] for d in drives))
    by = {(d["model"], d["condition"]): d for d in drives}
    lines += ["", "| condition | " + " | ".join(models) + " |", "|---|" + "---|" * len(models)]
    for condition in conditions:
        cells = []
        for model in models:
            drive = by.get((model, condition))
            if drive is None:
                cells.append("—")
            elif passed(drive):
                cells.append("**lapped**" if not drive["crashed"] else "lapped, then a crash")
            else:
                cells.append(f"crash at {drive['laps']:.2f} laps")
        lines.append(f"| {condition} | " + " | ".join(cells) + " |")
    totals = [sum(passed(by[(m, c)]) for c in conditions if (m, c) in by) for m in models]
    cells = [f"**{total} of {len(conditions)}**" for total in totals]
    lines.append("| **conditions lapped** | " + " | ".join(cells) + " |")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "comparison.md").write_text("\n".join(lines) + "\n")

    figure, (speed, loss, laps) = plt.subplots(1, 3, figsize=(14, 4.2))
    x = np.arange(2)
    bars = (("preprocess_p50", "preprocessing alone"), ("e2e_p50", "step"))
    for offset, (key, label) in zip((-0.2, 0.2), bars, strict=True):
        speed.bar(x + offset, [times[f][key] for f in filters], 0.4, label=label)
    speed.set_xticks(x, filters)
    speed.set_ylabel("ms (p50, EARLY-LSTM, 848×480 → 212×120)")
    speed.set_title("latency (one edge-bench run)")
    speed.set_ylim(0, 1.3 * max(times[f]["e2e_p50"] for f in filters))
    speed.legend(loc="upper right")
    for index, f in enumerate(filters):
        values = [r["test"] * 1e3 for r in runs if r["filter"] == f]
        loss.scatter([index] * len(values), values, s=40)
        loss.hlines(np.mean(values), index - 0.2, index + 0.2, color="k")
    loss.set_xticks(x, filters)
    loss.set_xlim(-0.6, 1.6)
    loss.set_ylabel("test MSE ×10⁻³ (one dot per seed)")
    loss.set_title("open loop")
    share = [[passed(by[(m, c)]) if (m, c) in by else np.nan for m in models] for c in conditions]
    laps.imshow(np.array(share, float), cmap="RdYlGn", vmin=0, vmax=1, aspect="auto")
    laps.set_xticks(range(len(models)), models, rotation=45, ha="right")
    laps.set_yticks(range(len(conditions)), conditions, fontsize=7)
    laps.set_title("closed loop (green: lap completed)")
    figure.tight_layout()
    figure.savefig(args.out / "comparison.png", dpi=110)
    print(f"wrote comparison.md and comparison.png in {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
