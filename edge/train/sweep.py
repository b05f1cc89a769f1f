"""`edge-sweep`: the architecture × seed (× learning rate × normalization × padding) grid, and
the open-loop table.

Every cell is one `edge-train` run in `OUT/<architecture>-lr<rate>-s<seed>[-<normalization>][-padded]/`;
a finished cell (its best checkpoint has a test loss) is skipped and an unfinished one resumed,
so the sweep itself can be interrupted and rerun. Each architecture keeps the setting (learning
rate, normalization, padding) with the lowest mean validation loss. `--paper-protocol` is the
paper's search: learning rate {1e-3, 1e-4, 1e-5} × the four normalizations × padded or not, 3
seeds, each seed with its own train/val/test split (`--split-per-seed`); 72 runs per
architecture, 1,440 for the 20, which is a Ray cluster's job:
`edge-sweep DATASET --out OUT --paper-protocol --ray auto`.
Cells run one after another here, or as Ray tasks with `--ray ADDRESS` (`auto` joins the
cluster this machine belongs to; `local` starts one on this machine): the run directories
must then be on storage every node sees.

Output: `OUT/open-loop.md` and `OUT/open-loop.json`: test MSE ×10⁻³ (rad²), mean ± std over
seeds, beside the paper's table (DESIGN §3; the paper's units are its own steering scale, so
compare the ranking, not the absolute numbers).
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
from dataclasses import asdict, replace
from pathlib import Path

from edge.models.config import ARCHITECTURES, CORES, NORMALIZATIONS
from edge.ray_tasks import as_finished
from edge.train.trainer import TrainingError, TrainSettings, train

# The paper's open-loop table: test MSE ×10⁻³, mean ± std over 3 seeds (DESIGN §3), by core.
_PAPER_ROWS = {
    "early": ((7.53, 0.49), (11.73, 3.82), (12.60, 4.42), (8.23, 1.71)),
    "late": ((5.93, 0.77), (9.93, 1.02), (8.97, 1.63), (7.80, 0.92)),
    "zacn": ((8.27, 1.22), (10.27, 0.90), (9.53, 1.17), (8.07, 1.10)),
    "dcn": ((8.77, 1.63), (22.50, 9.75), (11.65, 1.85), (9.37, 1.88)),
    "rgb": ((9.57, 2.37), (13.30, 1.91), (11.87, 1.74), (12.00, 2.14)),
}
PAPER_OPEN_LOOP = {
    f"{extractor}-{core}": value
    for extractor, row in _PAPER_ROWS.items()
    for core, value in zip(CORES, row, strict=True)
}


PAPER_LEARNING_RATES = (1e-3, 1e-4, 1e-5)


def cell_name(settings: TrainSettings) -> str:
    name = f"{settings.architecture}-lr{settings.learning_rate:g}-s{settings.seed}"
    if settings.normalization != "none":
        name += f"-{settings.normalization}"
    return name + ("-padded" if settings.padded else "")


def setting_of(row: dict) -> tuple:
    """What the search chooses between: (learning rate, normalization, padded)."""
    return row["learning_rate"], row.get("normalization", "none"), row.get("padded", False)


def run_cell(dataset: str, out: str, settings: TrainSettings) -> dict:
    """One grid cell, resumed or skipped when already there; a plain-data result row."""
    from edge.models.checkpoint import CheckpointError, load_checkpoint

    run_dir = Path(out) / cell_name(settings)
    best = run_dir / "best.pt"
    try:
        facts = load_checkpoint(best).facts if best.exists() else {}
    except CheckpointError:
        facts = {}
    if "test_loss" not in facts:
        resume = (run_dir / "last.pt").exists()
        if not resume and run_dir.exists():
            shutil.rmtree(run_dir)  # stopped before its first epoch ended: nothing to resume
        train(dataset, run_dir, settings, resume=resume, progress=False)
        facts = load_checkpoint(best).facts
    history = json.loads((run_dir / "history.json").read_text())
    return {
        **asdict(settings),
        "run": str(run_dir),
        "val_loss": facts["val_loss"],
        "test_loss": facts["test_loss"],
        "best_epoch": facts["epoch"],
        "epochs_run": len(history),
        "seconds": sum(row["seconds"] for row in history),
    }


def summarize(rows: list[dict]) -> dict[str, dict]:
    """Per architecture: the setting (learning rate, normalization, padding) with the lowest
    mean validation loss, and the test MSE (×10⁻³) mean ± std over the seeds at that setting."""
    table = {}
    for architecture in dict.fromkeys(row["architecture"] for row in rows):
        by_setting: dict[tuple, list[dict]] = {}
        for row in rows:
            if row["architecture"] == architecture:
                by_setting.setdefault(setting_of(row), []).append(row)
        best = min(by_setting, key=lambda key: statistics.fmean(row["val_loss"] for row in by_setting[key]))
        tests = [1e3 * row["test_loss"] for row in by_setting[best]]
        rate, normalization, padded = best
        table[architecture] = {
            "learning_rate": rate,
            "normalization": normalization,
            "padded": padded,
            "seeds": sorted(row["seed"] for row in by_setting[best]),
            "test_mse_e3_mean": statistics.fmean(tests),
            "test_mse_e3_std": statistics.stdev(tests) if len(tests) > 1 else 0.0,
            "mean_epochs": statistics.fmean(row["epochs_run"] for row in by_setting[best]),
            "paper_test_mse_e3": PAPER_OPEN_LOOP.get(architecture),
        }
    return table


def markdown(
    table: dict[str, dict], note: str = "", archs=None, finished=None, expected=None, runs=None
) -> str:
    """The table; with `archs`, a row for each of them (— where none of its runs has finished),
    and with `expected`, how many of the runs have finished. Ranks are among the architectures
    shown: ours among those with results, the paper's among all of them."""
    archs = list(archs or table)
    lines = []
    if expected is not None and finished is not None and finished < expected:
        lines += [
            f"{finished} of {expected} runs finished (— : not yet; the same command continues the sweep).",
            "",
        ]
    lines += [
        "| model | lr | normalization | padded | seeds | test MSE ×10⁻³ (ours) | rank | paper | paper rank "
        "| epochs |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    ours = sorted(table, key=lambda a: table[a]["test_mse_e3_mean"])
    paper = sorted(archs, key=lambda a: PAPER_OPEN_LOOP[a][0])
    for architecture in archs:
        mean, std = PAPER_OPEN_LOOP[architecture]
        if architecture not in table:
            lines.append(f"| {architecture.upper()} | — | — | — | 0 | — | — | {mean:.2f} ± {std:.2f} | "
                         f"{paper.index(architecture) + 1} | — |")  # fmt: skip
            continue
        row = table[architecture]
        lines.append(
            f"| {architecture.upper()} | {row['learning_rate']:g} | {row.get('normalization', 'none')} | "
            f"{'yes' if row.get('padded') else 'no'} | {len(row['seeds'])} | "
            f"{row['test_mse_e3_mean']:.2f} ± {row['test_mse_e3_std']:.2f} | "
            f"{ours.index(architecture) + 1} | {mean:.2f} ± {std:.2f} | {paper.index(architecture) + 1} | "
            f"{row['mean_epochs']:.1f} |"
        )
    if len(table) >= 3:
        lines += ["", rank_agreement(table, runs)]
    return "\n".join(lines) + ("\n\n" + note if note else "") + "\n"


def _spearman(table: dict[str, dict], archs: list[str]) -> float:
    ours = {a: rank for rank, a in enumerate(sorted(archs, key=lambda a: table[a]["test_mse_e3_mean"]), 1)}
    paper = {a: rank for rank, a in enumerate(sorted(archs, key=lambda a: PAPER_OPEN_LOOP[a][0]), 1)}
    return statistics.correlation([ours[a] for a in archs], [paper[a] for a in archs])


AT_THE_MEAN = (
    0.95  # a run whose test MSE is at least this share of its test labels' variance predicts their mean
)


def rank_agreement(table: dict[str, dict], runs: list[dict] | None = None) -> str:
    """How our order of the architectures run agrees with the paper's order of the same ones:
    Spearman's ρ, and where the RGB-only models rank here and in the paper (its reading: depth
    helps). With `runs` that know their test labels' variance (`label_variance`, edge-sweep
    --recount): how many runs only predict the labels' mean, ρ's bootstrap interval over the
    architectures, and ρ among the architectures whose seeds mostly learnt."""
    archs = list(table)
    rho = _spearman(table, archs)
    said = f"Rank agreement with the paper over the {len(archs)} architectures run: Spearman ρ = {rho:.2f}"
    ours = {a: rank for rank, a in enumerate(sorted(archs, key=lambda a: table[a]["test_mse_e3_mean"]), 1)}
    paper = {a: rank for rank, a in enumerate(sorted(archs, key=lambda a: PAPER_OPEN_LOOP[a][0]), 1)}
    rgb = [a for a in archs if a.startswith("rgb-")]
    if rgb and len(rgb) < len(archs):
        here, there = (statistics.fmean(ranks[a] for a in rgb) for ranks in (ours, paper))
        said += f"; the {len(rgb)} RGB-only models' mean rank among them: {here:.1f} here, {there:.1f} there"
    said += "."
    known = [run for run in runs or [] if run.get("label_variance")]
    if not known:
        return said
    import numpy as np

    at_mean = [run for run in known if run["test_loss"] >= AT_THE_MEAN * run["label_variance"]]
    rng, draws = np.random.default_rng(0), []
    for _ in range(2000):
        picked = list(rng.choice(archs, len(archs)))
        if len({table[a]["test_mse_e3_mean"] for a in picked}) > 2:
            draws.append(_spearman(table, picked))
    low, high = np.percentile(draws, [5, 95])
    stalled = {id(run) for run in at_mean}
    learnt = [
        a
        for a in archs
        if 2 * sum(id(r) in stalled for r in known if r["architecture"] == a) < len(table[a]["seeds"])
    ]
    variance = 1e3 * statistics.fmean(run["label_variance"] for run in known)
    said += (
        f" {len(at_mean)} of {len(known)} runs only predict their test labels' mean (test MSE at least "
        f"{AT_THE_MEAN:.0%} of the labels' variance, ≈ {variance:.1f} ×10⁻³); bootstrapped over the "
        f"architectures, ρ lies within {low:.2f}–{high:.2f} (5–95 %)"
    )
    if len(learnt) >= 3:
        rho_learnt = _spearman(table, learnt)
        said += (
            f", and among the {len(learnt)} architectures whose seeds mostly learnt it is {rho_learnt:.2f}"
        )
    return said + "."


def label_variance(dataset: Path, split_seed: int) -> float:
    """The variance of the steering labels of a split's test recordings: the MSE of a model that
    predicts their mean."""
    import numpy as np

    from edge.data.loader import dataset_split, read_manifest

    manifest = read_manifest(dataset)
    test = set(dataset_split(manifest, split_seed)["test"])
    labels = []
    for shard in manifest["shards"]:
        if shard["recording"] in test:
            with np.load(Path(dataset) / shard["file"]) as data:
                labels.append(data["steering_rad"].astype(np.float64))
    return float(np.concatenate(labels).var())


def grid(
    base: TrainSettings, archs, seeds, rates, normalizations, paddings, split_per_seed: bool
) -> list[TrainSettings]:
    """Every cell of the search: architecture × learning rate × normalization × padding × seed;
    with `split_per_seed`, the seed also draws the train/val/test split."""
    return [
        replace(
            base,
            architecture=a,
            seed=s,
            learning_rate=r,
            normalization=n,
            padded=p,
            split_seed=s if split_per_seed else base.split_seed,
        )
        for a in archs
        for r in rates
        for n in normalizations
        for p in paddings
        for s in seeds
    ]


def finished_rows(table_file: Path, cells: list[TrainSettings]) -> list[dict]:
    """The rows of `table_file` (an open-loop.json) that are cells of this sweep, trained with
    the same settings: kept, not trained again, even where their run directories are gone (a
    sweep continued on another machine from its published table)."""
    if not table_file.is_file():
        return []
    wanted = {cell_name(cell): asdict(cell) for cell in cells}
    defaults = asdict(TrainSettings())  # a setting added since a row was trained had its default then
    rows = json.loads(table_file.read_text())["runs"]
    return [
        row
        for row in rows
        if (settings := wanted.get(Path(row["run"]).name)) is not None
        and all(row.get(key, defaults[key]) == value for key, value in settings.items() if key != "device")
    ]


def run_grid(
    dataset: str,
    out: Path,
    cells: list[TrainSettings],
    ray_address: str | None,
    on_row=lambda rows: None,
    kept: list[dict] = (),
) -> list[dict]:
    """Every cell's row (`kept` rows stand for their cells); `on_row(rows so far)` after each
    finished cell (the table of what has finished is written then, so an interrupted sweep has
    its table)."""
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = list(kept)
    done = {Path(row["run"]).name for row in rows}
    cells = [cell for cell in cells if cell_name(cell) not in done]
    if ray_address is None:
        from tqdm import tqdm

        for cell in tqdm(cells, desc="sweep", unit="run"):
            rows.append(run_cell(dataset, str(out), cell))
            on_row(rows)
        return rows
    # One CPU per run (each trains with torch's own threads), a GPU where the cluster has one.
    jobs = [(dataset, str(out.resolve()), cell) for cell in cells]
    for row in as_finished(run_cell, jobs, ray_address, TrainingError, "sweep (Ray)", gpu=True):
        rows.append(row)
        on_row(rows)
    return rows


def _parser() -> argparse.ArgumentParser:
    from edge.train.__main__ import add_training_options

    parser = argparse.ArgumentParser(prog="edge-sweep", description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--archs", nargs="+", choices=ARCHITECTURES, default=list(ARCHITECTURES))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--lrs", nargs="+", type=float, default=[1e-3])
    parser.add_argument("--normalizations", nargs="+", choices=NORMALIZATIONS, help="search these too")
    parser.add_argument("--paddings", nargs="+", choices=["valid", "same"], help="search these too")
    parser.add_argument(
        "--split-per-seed", action="store_true", help="each seed its own train/val/test split (the paper's)"
    )
    parser.add_argument(
        "--paper-protocol",
        action="store_true",
        help="the paper's search: lr 1e-3/1e-4/1e-5 × every normalization × padding, split per seed",
    )
    parser.add_argument(
        "--ray", metavar="ADDRESS", help="run the cells as Ray tasks (auto | local | host:port)"
    )
    parser.add_argument("--note", default="", help="a line under the table (e.g. the data it was trained on)")
    parser.add_argument(
        "--publish",
        type=Path,
        help="also write the table here after every run, and keep the runs already in its open-loop.json",
    )
    add_training_options(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    from edge.train.__main__ import settings_from

    args = _parser().parse_args(argv)
    base = settings_from(args, args.archs[0], args.seeds[0], args.lrs[0])
    rates, normalizations = args.lrs, args.normalizations or [base.normalization]
    paddings = [padding == "same" for padding in args.paddings] if args.paddings else [base.padded]
    if args.paper_protocol:
        rates, normalizations, paddings = PAPER_LEARNING_RATES, NORMALIZATIONS, (False, True)
    cells = grid(
        base,
        args.archs,
        args.seeds,
        rates,
        normalizations,
        paddings,
        args.split_per_seed or args.paper_protocol,
    )

    places = [args.out] + ([args.publish] if args.publish else [])
    kept = {
        Path(row["run"]).name: row
        for place in places
        for row in finished_rows(place / "open-loop.json", cells)
    }

    variances: dict[int, float] = {}

    def save(rows: list[dict]) -> str:
        for row in rows:  # what predicting the test labels' mean would score, per split
            if "label_variance" not in row:
                seed = row["split_seed"]
                variances.setdefault(seed, label_variance(args.dataset, seed))
                row["label_variance"] = variances[seed]
        table = summarize(rows)
        text = markdown(table, args.note, args.archs, len(rows), len(cells), rows)
        for place in places:
            place.mkdir(parents=True, exist_ok=True)
            data = {"table": table, "runs": rows, "expected_runs": len(cells)}
            (place / "open-loop.json").write_text(json.dumps(data, indent=2))
            (place / "open-loop.md").write_text(text)
        return text

    try:
        rows = run_grid(str(args.dataset), args.out, cells, args.ray, save, list(kept.values()))
    except TrainingError as error:
        print(f"edge-sweep: error: {error}", file=sys.stderr)
        return 2
    print(save(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
