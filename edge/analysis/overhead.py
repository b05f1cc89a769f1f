"""The car's path from an overhead (ceiling or dome) camera video, with OpenCV.

The car is what moves: the background is the per-pixel median of frames sampled across the
video; in each frame the largest blob that differs from it (after a morphological opening)
is the car, and its centroid the car's position. A homography from four or more floor points
whose positions you know (pixels ↔ metres; `cv2.findHomography`) turns pixels into metres.
Calibration file (JSON): `{"pixels": [[u, v], …], "world_m": [[x, y], …]}`.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from edge.errors import EdgeError


class TrackingError(EdgeError):
    pass


def read_frames(video: Path):
    capture = cv2.VideoCapture(str(video))
    if not capture.isOpened():
        raise TrackingError(f"{video}: OpenCV cannot open this video")
    try:
        while True:
            ok, frame = capture.read()
            if not ok:
                return
            yield frame
    finally:
        capture.release()


def background(video: Path, samples: int = 25) -> np.ndarray:
    """The per-pixel median of `samples` frames spread over the video (BGR uint8)."""
    count = int(cv2.VideoCapture(str(video)).get(cv2.CAP_PROP_FRAME_COUNT)) or 1
    wanted = set(np.linspace(0, count - 1, min(samples, count)).astype(int).tolist())
    picked = [frame for index, frame in enumerate(read_frames(video)) if index in wanted]
    if not picked:
        raise TrackingError(f"{video}: no frames")
    return np.median(np.stack(picked), axis=0).astype(np.uint8)


def track_pixels(video: Path, threshold: int = 40, min_area_px: int = 20) -> np.ndarray:
    """The car's centroid in each frame [N, 2] (u, v pixels; NaN where nothing moved)."""
    reference = cv2.cvtColor(background(video), cv2.COLOR_BGR2LAB).astype(np.int16)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
    path = []
    for frame in read_frames(video):
        difference = np.abs(cv2.cvtColor(frame, cv2.COLOR_BGR2LAB).astype(np.int16) - reference).sum(axis=2)
        moving = cv2.morphologyEx((difference > threshold).astype(np.uint8), cv2.MORPH_OPEN, kernel)
        count, _, stats, centroids = cv2.connectedComponentsWithStats(moving)
        if count < 2 or stats[1:, cv2.CC_STAT_AREA].max() < min_area_px:
            path.append((np.nan, np.nan))
            continue
        largest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        path.append(tuple(centroids[largest]))
    return np.array(path, float)


def read_calibration(path: Path) -> np.ndarray:
    """The pixel → metres homography from the calibration file."""
    try:
        data = json.loads(Path(path).read_text())
        pixels = np.asarray(data["pixels"], np.float64)
        world = np.asarray(data["world_m"], np.float64)
    except (OSError, KeyError, ValueError, TypeError) as error:
        raise TrackingError(
            f"{path}: not a calibration file ({{'pixels': …, 'world_m': …}}): {error}"
        ) from None
    if len(pixels) < 4 or pixels.shape != world.shape:
        raise TrackingError(f"{path}: needs at least 4 pixel ↔ world point pairs of the same count")
    homography, _ = cv2.findHomography(pixels, world)
    if homography is None:
        raise TrackingError(f"{path}: the points do not define a homography (collinear?)")
    return homography


def to_world(pixels: np.ndarray, homography: np.ndarray) -> np.ndarray:
    points = cv2.perspectiveTransform(pixels.reshape(-1, 1, 2).astype(np.float64), homography)
    return points.reshape(-1, 2)


def plot_path(image_bgr: np.ndarray, pixels: np.ndarray, path: Path) -> Path:
    """The tracked path drawn over a video frame (PNG)."""
    canvas = image_bgr.copy()
    points = pixels[np.isfinite(pixels).all(axis=1)].round().astype(np.int32)
    if len(points) > 1:
        cv2.polylines(canvas, [points.reshape(-1, 1, 2)], False, (255, 160, 0), 2, cv2.LINE_AA)
    cv2.imwrite(str(path), canvas)
    return path
