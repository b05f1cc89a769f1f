"""Does a model hold its recurrent state over a drive? On the car the state runs on from the
first frame to the last; in training it starts from zero every 16-frame window. This runs a
model over whole spans of its test recordings both ways and compares the error, quarter by
quarter of the span: a core that holds its state errs alike both ways, one whose state drifts
beyond the windows it was trained on errs more and more with the state carried (and steers the
car off the track after a few seconds, whatever its open-loop test loss says)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from edge.analysis.inputs import AnalysisError

WINDOW = 16  # the training windows where a checkpoint names none (edge-train's default)
DRIFTS = 1.5  # carried / windowed MSE past the first quarter above which the state drifts


def state_drift(
    model, dataset: Path, recordings: list[int], length: int = 256, spans: int = 8, window: int = WINDOW
) -> dict:
    """MSE per quarter of `spans` spans of `length` frames of `recordings`, the state carried
    through each span ("carried") and zeroed every `window` frames, the model's training
    windows ("windowed"), and their ratio past the first quarter (where both have warmed up)."""
    import torch

    from edge.data.loader import SequenceDataset

    if length < 2 * window:
        raise AnalysisError(f"--length {length}: give at least {2 * window} frames (two training windows)")

    data = SequenceDataset(
        dataset, recordings, sequence=length, stride=length, with_depth=model.config.uses_depth
    )
    if len(data) == 0:
        raise AnalysisError(
            f"{dataset}: no stretch of {length} frames in recordings {recordings} "
            "(shards are cut every 256 frames); give a smaller --length"
        )
    quarter = length // 4
    errors = {"carried": np.zeros((0, length)), "windowed": np.zeros((0, length))}
    with torch.no_grad():
        for index in np.linspace(0, len(data) - 1, min(spans, len(data))).round().astype(int):
            frames, steering = data[int(index)]
            frames, steering = torch.as_tensor(frames)[None], torch.as_tensor(steering)
            carried = model(frames)[0].reshape(-1)
            windowed = torch.cat(
                [model(frames[:, k : k + window])[0].reshape(-1) for k in range(0, length, window)]
            )
            for name, prediction in (("carried", carried), ("windowed", windowed)):
                squared = ((prediction - steering) ** 2).numpy()[None]
                errors[name] = np.concatenate([errors[name], squared])
    result = {
        name: [float(e[:, q * quarter : (q + 1) * quarter].mean()) for q in range(4)]
        for name, e in errors.items()
    }
    later = {name: float(e[:, quarter:].mean()) for name, e in errors.items()}
    result["ratio"] = later["carried"] / max(later["windowed"], 1e-12)
    result["spans"], result["window"] = len(errors["carried"]), window
    return result


def drift_table(rows: dict[str, dict], length: int) -> str:
    """Markdown: one row per model, the MSE (×10⁻³) per quarter both ways, the ratio, a verdict."""
    quarters = [f"frames {q * length // 4}–{(q + 1) * length // 4}" for q in range(4)]
    lines = [
        f"| model | spans | window | {' | '.join(quarters)} "
        "| carried / windowed past the first quarter | state |",
        "|---|---:|---:|" + "---:|" * 4 + "---:|---|",
    ]
    for name, row in rows.items():
        cells = [
            f"{c * 1e3:.2f} / {w * 1e3:.2f}" for c, w in zip(row["carried"], row["windowed"], strict=True)
        ]
        verdict = "**drifts**" if row["ratio"] > DRIFTS else "holds"
        row_cells = [name, row["spans"], row["window"], *cells, f"{row['ratio']:.2f}", verdict]
        lines.append("| " + " | ".join(str(cell) for cell in row_cells) + " |")
    lines.append("")
    lines.append(
        f"MSE ×10⁻³ (rad²) on the models' own test recordings, state carried through {length} frames / "
        "zeroed at each of the model's training windows (its window, in frames); "
        f"a ratio above {DRIFTS} says the state drifts."
    )
    return "\n".join(lines) + "\n"
