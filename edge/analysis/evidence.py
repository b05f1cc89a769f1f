"""The closed-loop study as evidence: its drives counted per architecture over its seeds and per
group of conditions, as k of n passed with a 95 % Wilson interval; each seed's test MSE beside
its pass rate, and whether open-loop MSE predicts closed-loop passing (Spearman's ρ over the
driven seeds, with a bootstrap interval).

A model named `ARCH-sN` (a run directory of scripts/seed-study-train.sh) is seed N of ARCH; any
other name is an architecture of its own, one seed.
"""

from __future__ import annotations

import math
import re

import numpy as np

from edge.analysis.conditions import DELAYS_MS, PAPER_PERTURBATIONS, ood_family

SEEDED = re.compile(r"^(?P<architecture>.+)-s(?P<seed>\d+)$")
Z95 = 1.959964


def architecture_of(model: str) -> tuple[str, int]:
    """("early-lstm", 2) for "early-lstm-s2"; (model, 0) for a model of one seed."""
    match = SEEDED.match(model)
    return (match["architecture"], int(match["seed"])) if match else (model, 0)


def groups() -> list[tuple[str, object]]:
    """(label, condition → bool), in the report's order; a condition falls in the first that
    takes it."""
    family = ood_family()
    halls = {hall["name"] for hall in family["halls"]}
    layouts = {layout["name"] for layout in family["layouts"]}
    more = ("noise ", "camera noise", "drops (")
    papers = ("clean", *PAPER_PERTURBATIONS)
    return [
        ("the paper's: test layout clean, its noise, 23 of 30 fps", lambda c: c in papers),
        ("the car's delay (66, 100 ms)", lambda c: c.startswith("delay ")),
        ("unseen layouts (held-out seeds of the training generator)", lambda c: "unseen layout" in c),
        ("declared out of distribution: halls", lambda c: c in halls),
        ("declared out of distribution: layouts", lambda c: c in layouts),
        ("test layout: more noise, fewer frames", lambda c: c.startswith(more)),
        ("other halls (the dark hall lies inside training)", lambda c: True),
    ]  # fmt: skip


def group_of(condition: str, ordered=None) -> str:
    return next(label for label, takes in (ordered or groups()) if takes(condition))


def passed(run) -> bool:
    return not run.crashed and run.laps >= run.laps_target - 1e-6


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of k successes in n (95 % by default), as fractions."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def kn(k: int, n: int) -> str:
    if n == 0:
        return "—"
    low, high = wilson(k, n)
    return f"{k}/{n} ({100 * low:.0f}–{100 * high:.0f} %)"


def verdicts(runs, architectures: list[str]) -> list[str]:
    """A row per architecture (over its seeds), a column per group of conditions and one for
    all: drives passed, k/n with the 95 % Wilson interval."""
    ordered = groups()
    labels = [label for label, _ in ordered]
    counts: dict[tuple[str, str], list[int]] = {}
    seeds: dict[str, set[int]] = {}
    for run in runs:
        architecture, seed = architecture_of(run.model)
        seeds.setdefault(architecture, set()).add(seed)
        for key in ((architecture, group_of(run.condition, ordered)), (architecture, "all")):
            tally = counts.setdefault(key, [0, 0])
            tally[0] += passed(run)
            tally[1] += 1
    used = [label for label in labels if any((a, label) in counts for a in architectures)]
    lines = [
        "| model | seeds | " + " | ".join(used) + " | all conditions |",
        "|---|---:|" + "---|" * (len(used) + 1),
    ]
    for architecture in architectures:
        cells = [kn(*counts.get((architecture, label), (0, 0))) for label in [*used, "all"]]
        lines.append(f"| {architecture} | {len(seeds.get(architecture, ()))} | " + " | ".join(cells) + " |")
    return lines


def seed_rows(runs, test_mse: dict[str, float]) -> tuple[list[str], str]:
    """Each driven seed: its test MSE and its drives passed; and what the MSE says of passing
    (Spearman's ρ between test MSE and pass rate over the seeds, a bootstrap 95 % interval)."""
    tally: dict[str, list[int]] = {}
    for run in runs:
        entry = tally.setdefault(run.model, [0, 0])
        entry[0] += passed(run)
        entry[1] += 1
    models = sorted(tally, key=lambda m: (architecture_of(m), m))
    lines = ["| model | seed | test MSE ×10⁻³ | drives passed |", "|---|---:|---:|---|"]
    for model in models:
        architecture, seed = architecture_of(model)
        mse = test_mse.get(model)
        shown = "—" if mse is None else f"{1e3 * mse:.2f}"
        lines.append(f"| {architecture} | {seed} | {shown} | {kn(*tally[model])} |")
    known = [m for m in models if test_mse.get(m) is not None]
    return lines, rank_correlation([test_mse[m] for m in known], [tally[m][0] / tally[m][1] for m in known])


def rank_correlation(mse: list[float], rate: list[float], draws: int = 2000, seed: int = 0) -> str:
    """Spearman's ρ of test MSE against pass rate (negative: a lower MSE passes more), with a
    bootstrap 95 % interval over the models, as one sentence."""
    from scipy.stats import spearmanr

    if len(mse) < 4 or len(set(rate)) < 2 or len(set(mse)) < 2:
        return f"Too few driven models ({len(mse)}) or no spread in their results for a rank correlation."
    rho = float(spearmanr(mse, rate).statistic)
    rng, values = np.random.default_rng(seed), []
    x, y = np.asarray(mse), np.asarray(rate)
    for _ in range(draws):
        pick = rng.integers(0, len(x), len(x))
        if len(set(x[pick])) > 1 and len(set(y[pick])) > 1:
            values.append(spearmanr(x[pick], y[pick]).statistic)
    low, high = np.percentile(values, [2.5, 97.5]) if values else (math.nan, math.nan)
    says = "predicts" if high < 0 else "does not reliably predict"
    return (
        f"Spearman's ρ between test MSE and the share of drives passed over the {len(mse)} driven "
        f"models: {rho:+.2f} (bootstrap 95 % {low:+.2f} … {high:+.2f}): open-loop MSE {says} "
        "closed-loop passing here."
    )


def delay_note() -> str:
    return (
        "Every condition but the car's delay acts on a frame the instant it is rendered (0 ms from the "
        f"frame to the wheels); the delay conditions add {' and '.join(f'{ms:g}' for ms in DELAYS_MS)} ms "
        "(a D435's color frame reaches the host ~60–70 ms after exposure)."
    )
