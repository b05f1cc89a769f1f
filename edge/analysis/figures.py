"""Pictures and tables of the analyses: attention overlays, the noise-robustness table and plot."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

PAPER_SSIM = (0.86, 0.75, 0.67)  # the paper's EARLY-LSTM on the real car, at variance 0.1, 0.2, 0.3


def overlay(rgb: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The mask as a heat map over the frame (RGB uint8)."""
    import cv2

    heat = cv2.applyColorMap((255 * mask).astype(np.uint8), cv2.COLORMAP_JET)[..., ::-1]
    return (0.5 * rgb + 0.5 * heat).astype(np.uint8)


def depth_view(depth_m: np.ndarray) -> np.ndarray:
    """Depth in metres as a gray RGB image (0 … 5 m)."""
    gray = (255 * np.clip(depth_m / 5.0, 0, 1)).astype(np.uint8)
    return np.repeat(gray[..., None], 3, axis=2)


def attention_panels(display: np.ndarray, frame, masks: dict, index: int) -> list[np.ndarray]:
    """One overlay per attention map of frame `index` (depth maps over the depth view)."""
    return [
        overlay(depth_view(frame[3].numpy()) if key == "depth" else display, mask[index].numpy())
        for key, mask in masks.items()
    ]


def write_attention(display: np.ndarray, frames, masks: dict, out: Path, mp4: bool) -> int:
    """`attention-NNNN.png` per frame (the frame, then each map over it), and with `mp4`
    `attention.mp4`; returns the number of images."""
    import cv2

    out.mkdir(parents=True, exist_ok=True)
    images = []
    for index in range(len(frames)):
        image = np.concatenate(
            [display[index]] + attention_panels(display[index], frames[index], masks, index), axis=1
        )
        cv2.imwrite(str(out / f"attention-{index:04d}.png"), image[..., ::-1])
        images.append(image)
    if mp4:
        height, width = images[0].shape[:2]
        writer = cv2.VideoWriter(
            str(out / "attention.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 10, (width, height)
        )
        for image in images:
            writer.write(image[..., ::-1])
        writer.release()
    return len(images)


def write_noise_report(rows: dict, variances, out: Path) -> str:
    """`noise.json`, `noise.md` and `noise.png` of {model: {variance: {map: mean SSIM}}} beside
    the paper's figures; returns the markdown table."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    (out / "noise.json").write_text(json.dumps(rows, indent=2))
    lines = ["| model | map | SSIM @" + " | @".join(str(v) for v in variances) + " |"]
    lines.append("|---|---|" + "---|" * len(variances))
    lines.append(
        "| paper EARLY-LSTM (real car) | frame | " + " | ".join(f"{v:.2f}" for v in PAPER_SSIM) + " |"
    )
    figure, axis = plt.subplots(figsize=(6, 4))
    for name, by_variance in rows.items():
        for key in by_variance[str(variances[0])]:
            values = [by_variance[str(v)][key] for v in variances]
            lines.append(f"| {name.upper()} | {key} | " + " | ".join(f"{v:.2f}" for v in values) + " |")
            axis.plot(variances, values, marker="o", label=f"{name} ({key})")
    axis.plot((0.1, 0.2, 0.3), PAPER_SSIM, "k--", label="paper EARLY-LSTM")
    axis.set_xlabel("Gaussian noise variance on RGB")
    axis.set_ylabel("SSIM of attention (noisy vs clean)")
    axis.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(out / "noise.png", dpi=120)
    plt.close(figure)
    table = "\n".join(lines) + "\n"
    (out / "noise.md").write_text(table)
    return table
