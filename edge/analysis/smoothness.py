"""Steering smoothness: the distribution of |Δ steering| between consecutive commands."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def steering_changes(steering_rad: np.ndarray) -> np.ndarray:
    """|Δ steering| (rad) between consecutive commands, NaN commands left out."""
    steering = np.asarray(steering_rad, dtype=np.float64)
    steering = steering[np.isfinite(steering)]
    return np.abs(np.diff(steering))


def posthoc_steering(model_path: Path, chunks: list[dict]) -> np.ndarray:
    """The exported model run again on every recorded frame of an episode's chunks, in order
    (the post-hoc inference the paper compares real-time commands with)."""
    from runtime.frames import Frameset
    from runtime.inference import OnnxPolicy

    policy = OnnxPolicy(model_path)
    steering = []
    for chunk in chunks:
        for row in range(len(chunk["rgb"])):
            depth = chunk["depth"][row].copy() if "depth" in chunk else None
            steering.append(policy.step(Frameset.of(chunk["rgb"][row].copy(), depth, row, 0.0)))
    return np.array(steering)


def summary(changes: np.ndarray) -> dict[str, float]:
    return {
        "commands": int(len(changes) + 1),
        "mean_rad": float(changes.mean()) if len(changes) else 0.0,
        "p95_rad": float(np.percentile(changes, 95)) if len(changes) else 0.0,
        "max_rad": float(changes.max()) if len(changes) else 0.0,
    }


def plot_histograms(series: dict[str, np.ndarray], path: str | Path, title: str = "") -> Path:
    """One histogram per labelled series of steering commands (log-scaled counts), mean and
    95th percentile in the legend; written as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    changes = {label: steering_changes(values) for label, values in series.items()}
    top = max((float(c.max()) for c in changes.values() if len(c)), default=0.01)
    bins = np.linspace(0.0, max(top, 1e-3), 50)
    figure, axis = plt.subplots(figsize=(7, 4))
    for label, values in changes.items():
        facts = summary(values)
        axis.hist(
            values,
            bins=bins,
            histtype="step",
            linewidth=1.5,
            label=f"{label}: mean {facts['mean_rad']:.4f}, p95 {facts['p95_rad']:.4f} rad",
        )
    axis.set_yscale("log")
    axis.set_xlabel("|Δ steering| between consecutive commands (rad)")
    axis.set_ylabel("commands")
    axis.set_title(title or "Steering smoothness")
    axis.legend(fontsize=8)
    figure.tight_layout()
    path = Path(path)
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path
