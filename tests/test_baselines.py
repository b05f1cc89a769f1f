"""TinyLidarNet: its shape, training on expert scans, ONNX export, and the closed loop."""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("pybullet")

from edge.baselines.tinylidarnet import (  # noqa: E402
    OnnxLidarPolicy,
    TinyLidarNet,
    drive_lidar,
    expert_scans,
    export_tinylidarnet,
    train_tinylidarnet,
)
from edge.sim.track import Track  # noqa: E402


def test_the_network_follows_the_published_layers():
    model = TinyLidarNet()
    convs = [m for m in model.convs if isinstance(m, torch.nn.Conv1d)]
    assert [(c.out_channels, c.kernel_size[0], c.stride[0]) for c in convs] == [
        (24, 10, 4), (36, 8, 4), (48, 4, 2), (64, 3, 1), (64, 3, 1)
    ]  # fmt: skip
    dense = [m.out_features for m in model.dense if isinstance(m, torch.nn.Linear)]
    assert dense == [100, 50, 10, 2] and dense and model.dense[1].in_features == 64 * 11  # 541 beams in
    out = model(torch.full((3, 1081), float("inf")))  # no returns at all: still finite, in range
    assert out.shape == (3, 2) and torch.isfinite(out).all() and (out[:, 0].abs() <= 0.4).all()


def test_trained_on_expert_scans_it_exports_and_drives_the_simulated_car(tmp_path):
    recordings = [
        expert_scans(Track.load(name), laps=0.15, seed=i) for i, name in enumerate(["oval", "kidney"])
    ]
    assert recordings[0][0].shape[1] == 1081 and len(recordings[0][0]) == len(recordings[0][1])
    training = train_tinylidarnet(recordings, epochs=3, progress=False, patience=5)
    assert training.val_loss < training.history[0]["val_loss"]
    path = export_tinylidarnet(training.model, tmp_path / "tinylidarnet.onnx")
    policy = OnnxLidarPolicy(path)
    scan = recordings[1][0][5]
    with torch.no_grad():
        expected = float(training.model(torch.from_numpy(scan[None]))[0, 0])
    assert policy.steering(scan) == pytest.approx(expected, abs=1e-5)
    report = drive_lidar(Track.load("oval"), policy, laps=0.05)
    assert report.frames > 10 and len(report.trajectory) == report.frames
    assert report.crashed or report.laps >= 0.05
