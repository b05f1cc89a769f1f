"""The bundled models' training, from what each file says about itself (its metadata's training
facts): the table docs/reproducing-the-paper.md shows.

    python -m tools.bundled_models
"""

from __future__ import annotations

from pathlib import Path

from edge.metadata import read_metadata

BUNDLED = Path(__file__).resolve().parent.parent / "edge" / "sim" / "models"


def table(directory: Path = BUNDLED) -> str:
    lines = [
        "| model | frames (camera → model, filter) | best epoch (of at most) | val MSE ×10⁻³ "
        "| test MSE ×10⁻³ | seed | trained at duty |",
        "|---|---|---|---:|---:|---:|---:|",
    ]
    for path in sorted(directory.glob("*.onnx"), key=lambda path: (path.stem != "early-lstm", path.name)):
        metadata = read_metadata(path)
        facts, frame = metadata.training, metadata.frame
        recipe = facts.get("training", {})
        lines.append(
            f"| `{path.name}` ({metadata.architecture.upper()}) | {frame.raw_width}×{frame.raw_height} → "
            f"{frame.model_width}×{frame.model_height}, {frame.filter} | {facts['epoch']} "
            f"({recipe.get('epochs', '–')}) | {1e3 * facts['val_loss']:.2f} | {1e3 * facts['test_loss']:.2f} "
            f"| {recipe.get('seed', '–')} | {facts.get('duty', '–')} |"
        )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(table(), end="")
