"""`edge-train DATASET --out RUN [--arch early-lstm] [--lr 1e-3] [--seed 0] …`: one training run.

Interrupted? Run the same command with `--resume`: it continues after the last finished epoch.
Curves: `tensorboard --logdir RUN/tensorboard`. Export the result: `edge-export RUN/best.pt -o M.onnx`.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import fields
from pathlib import Path

import torch

from edge.models.config import ARCHITECTURES, FIDELITY_PRESETS, NORMALIZATIONS, ZACN_OFFSETS, ModelConfigError
from edge.train.trainer import AUTHORS_TRAINING_DEFAULTS, TrainingError, TrainSettings, train


def add_training_options(parser: argparse.ArgumentParser) -> None:
    defaults = TrainSettings()
    parser.add_argument(
        "--lr",
        type=float,
        default=None,
        help=f"Adam learning rate (default {defaults.learning_rate}; authors: 5e-4)",
    )
    parser.add_argument("--normalization", choices=NORMALIZATIONS, default=defaults.normalization)
    parser.add_argument("--padded", action="store_true", help="TF-'same' padded convolutions")
    parser.add_argument(
        "--fidelity",
        choices=list(FIDELITY_PRESETS),
        default=defaults.fidelity,
        help="paper: as its text (signed DCN offsets); authors: as their code (ReLU'd, their NCP seed, "
        "their ZACN offsets and padding; lr 5e-4, seed 20250703, windows in order, the last epoch tested)",
    )
    parser.add_argument(
        "--zacn-offsets",
        choices=ZACN_OFFSETS,
        default="",
        help="ZACN only, over --fidelity: aligned samples depth where the feature map's receptive fields are",
    )
    parser.add_argument("--split-seed", type=int, default=defaults.split_seed, help="train/val/test split")
    parser.add_argument("--epochs", type=int, default=defaults.epochs)
    parser.add_argument("--patience", type=int, default=defaults.patience)
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size)
    parser.add_argument("--sequence", type=int, default=defaults.sequence)
    parser.add_argument(
        "--carry-state",
        action="store_true",
        help="carry the state from window to window of a recording (truncated backpropagation "
        "through time), as the car carries it over a drive, in training, validation and test; "
        "for cores whose state drifts",
    )
    parser.add_argument(
        "--init-from",
        default=defaults.init_from,
        metavar="CHECKPOINT",
        help="start from this checkpoint's weights (the same architecture and dataset), e.g. to "
        "teach a trained model with --carry-state",
    )
    parser.add_argument("--device", default=defaults.device, help="auto | cpu | cuda | cuda:N")
    parser.add_argument(
        "--max-train-windows", type=int, default=None, help="train on a random subset per epoch (quick runs)"
    )
    parser.add_argument(
        "--max-val-windows", type=int, default=None, help="validate on a fixed, evenly spread subset"
    )


def settings_from(
    args: argparse.Namespace, architecture: str, seed: int | None, learning_rate: float | None
) -> TrainSettings:
    """The settings of the command line; a seed or learning rate not given is the fidelity's
    default (ours, or the authors' with --fidelity authors)."""
    values = {
        field.name: getattr(args, field.name) for field in fields(TrainSettings) if hasattr(args, field.name)
    }
    defaults = AUTHORS_TRAINING_DEFAULTS if values.get("fidelity") == "authors" else {}
    values.update(
        architecture=architecture,
        seed=seed if seed is not None else defaults.get("seed", TrainSettings.seed),
        learning_rate=learning_rate
        if learning_rate is not None
        else defaults.get("learning_rate", TrainSettings.learning_rate),
    )
    return TrainSettings(**values)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="edge-train", description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path, help="a dataset built with edge-data build")
    parser.add_argument("--out", type=Path, required=True, help="the run directory")
    parser.add_argument("--arch", choices=ARCHITECTURES, default="early-lstm")
    parser.add_argument("--seed", type=int, default=None, help="default 0 (authors: 20250703)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out")
    add_training_options(parser)
    args = parser.parse_args(argv)
    # Deterministic kernels where torch has them; a warning (not a failure) for the others.
    torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        result = train(
            args.dataset, args.out, settings_from(args, args.arch, args.seed, args.lr), args.resume
        )
    except (TrainingError, ModelConfigError) as error:
        print(f"edge-train: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("edge-train: interrupted; continue with the same command and --resume", file=sys.stderr)
        return 130
    test = f", test MSE {result.test_loss:.3e}" if result.test_loss is not None else ""
    print(
        f"{result.epochs_run} epochs ({'stopped early' if result.stopped_early else 'epoch limit'}); "
        f"best epoch {result.best_epoch}: val MSE {result.best_val_loss:.3e} → {result.best_checkpoint}"
        f"{test} ({result.tested_checkpoint.name})"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
