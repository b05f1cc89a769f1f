"""`python -m edge.train.plot RUN… --out curves.png`: training and validation loss per epoch."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def plot_runs(runs: list[Path], out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(7, 4))
    for index, run in enumerate(runs):
        history = json.loads((run / "history.json").read_text())
        epochs = [row["epoch"] for row in history]
        color = f"C{index}"
        axis.plot(epochs, [row["train_loss"] for row in history], color=color, linestyle="--", alpha=0.6)
        axis.plot(
            epochs, [row["val_loss"] for row in history], color=color, marker="o", label=f"{run.name} (val)"
        )
        best = min(history, key=lambda row: row["val_loss"])
        axis.plot(best["epoch"], best["val_loss"], marker="*", markersize=14, color=color)
    axis.set_yscale("log")
    axis.set_xlabel("epoch")
    axis.set_ylabel("MSE (rad²); dashed: training")
    axis.set_title("Training on simulator data (★ best, kept as best.pt)")
    axis.legend()
    figure.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out, dpi=120)
    plt.close(figure)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m edge.train.plot", description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, nargs="+")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    for run in args.runs:
        if not (run / "history.json").is_file():
            parser.error(f"{run}: no history.json; not an edge-train run directory")
    print(f"wrote {plot_runs(args.runs, args.out)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
