"""TinyLidarNet (Zarrar et al. 2024): the LiDAR baseline the paper compares against on foil.

A 1-D CNN on a 2-D scan: every second beam of the 1081 (→ 541), Conv1D (24, k10, s4),
(36, k8, s4), (48, k4, s2), (64, k3), (64, k3) with ReLU, Flatten, Dense 100, 50, 10 (ReLU),
Dense 2 with tanh: steering (× the steering limit) and speed (× `max_speed_m_s`). Trained on
the simulator's expert drives (the same perturbed drives as the camera models, with the
scan instead of frames), exported to ONNX (raw ranges in, inf = no return; the clipping and
subsampling are in the graph) and driven in the same simulated car, world and report as
`edge-run --sim`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from edge.sim.expert import TRAINING_DUTY
from edge.sim.lidar import LidarModel
from runtime.config import SteeringSettings

# The tanh's reach: the car's widest steering either way (its servo range, the one owner); the
# simulated car holds each command to its range as the real one does.
MAX_STEERING_RAD = max(abs(limit) for limit in SteeringSettings().limits_rad)
MAX_SPEED_M_S = 2.0
RANGE_M = LidarModel().range_m


class TinyLidarNet(nn.Module):
    """ranges [N, 1081] in metres (inf = no return) → [N, 2]: steering (rad), speed (m/s)."""

    def __init__(self, beams: int = 1081):
        super().__init__()
        self.beams = beams
        layers, channels, length = [], 1, (beams + 1) // 2
        for filters, kernel, stride in ((24, 10, 4), (36, 8, 4), (48, 4, 2), (64, 3, 1), (64, 3, 1)):
            layers += [nn.Conv1d(channels, filters, kernel, stride), nn.ReLU()]
            channels, length = filters, (length - kernel) // stride + 1
        self.convs = nn.Sequential(*layers)
        self.dense = nn.Sequential(
            nn.Flatten(),
            nn.Linear(channels * length, 100),
            nn.ReLU(),
            nn.Linear(100, 50),
            nn.ReLU(),
            nn.Linear(50, 10),
            nn.ReLU(),
            nn.Linear(10, 2),
            nn.Tanh(),
        )
        self.register_buffer("scale", torch.tensor([MAX_STEERING_RAD, MAX_SPEED_M_S]))

    def forward(self, ranges: torch.Tensor) -> torch.Tensor:
        # No return (inf) reads as the maximum range; every second beam, in units of the range.
        ranges = torch.where(torch.isfinite(ranges), ranges, torch.full_like(ranges, RANGE_M))
        ranges = ranges.clamp(0.0, RANGE_M)[:, None, ::2] / RANGE_M
        return self.dense(self.convs(ranges)) * self.scale


def expert_scans(track, laps: float = 1.0, seed: int = 0, every: int = 2, duty: float = TRAINING_DUTY):
    """The expert's perturbed drive (the one behind `edge.sim.generate`'s episodes), recording
    LiDAR scans instead of frames: (ranges [n, 1081] float32, steering labels [n] rad, speed [n]
    m/s)."""
    from edge.sim.camera_model import CameraModel
    from edge.sim.expert import ExpertDrive
    from edge.sim.world import World

    drive = ExpertDrive(track, duty, 1 / 30, seed, perturbation_rad=0.06, perturbation_time_s=0.6)
    scans, labels = [], []
    with World(track, CameraModel(width=64, height=48), seed=seed) as world:
        for index, (label, _) in enumerate(drive.steps(drive.steps_for(laps))):
            if index % every == 0:
                scans.append(world.lidar(drive.car.state).astype(np.float32))
                labels.append(label)
    speeds = np.full(len(labels), drive.speed_m_s, np.float32)
    return np.stack(scans), np.array(labels, np.float32), speeds


@dataclass
class LidarTraining:
    model: TinyLidarNet
    history: list[dict]
    val_loss: float


def train_tinylidarnet(
    recordings: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
    epochs: int = 30,
    seed: int = 0,
    learning_rate: float = 1e-3,
    patience: int = 3,
    progress: bool = True,
) -> LidarTraining:
    """MSE on (steering, speed) scaled to [-1, 1]; the last recording validates; early stop."""
    torch.manual_seed(seed)
    model = TinyLidarNet()
    train_parts, val = recordings[:-1] or recordings, recordings[-1]

    def tensors(parts):
        scans = torch.from_numpy(np.concatenate([p[0] for p in parts]))
        targets = torch.from_numpy(
            np.stack([np.concatenate([p[1] for p in parts]), np.concatenate([p[2] for p in parts])], 1)
        )
        return scans, targets

    train_x, train_y = tensors(train_parts)
    val_x, val_y = tensors([val])
    optimizer = torch.optim.Adam(model.parameters(), lr=learning_rate, eps=1e-7)
    scale = model.scale
    best, best_state, bad, history = np.inf, None, 0, []
    for epoch in tqdm(range(1, epochs + 1), desc="TinyLidarNet", unit="epoch", disable=not progress):
        order = torch.randperm(len(train_x))
        for start in range(0, len(order), 64):
            batch = order[start : start + 64]
            loss = (((model(train_x[batch]) - train_y[batch]) / scale) ** 2).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        with torch.no_grad():
            val_loss = float((((model(val_x) - val_y) / scale) ** 2).mean())
        history.append({"epoch": epoch, "val_loss": val_loss})
        if val_loss < best:
            best, bad = val_loss, 0
            best_state = {k: v.clone() for k, v in model.state_dict().items()}
        else:
            bad += 1
            if bad >= patience:
                break
    model.load_state_dict(best_state)
    return LidarTraining(model.eval(), history, best)


def export_tinylidarnet(model: TinyLidarNet, path: Path) -> Path:
    """ONNX: `ranges` float32 [1, 1081] (metres, inf = no return) → `command` [1, 2]."""
    path = Path(path)
    with torch.no_grad():
        torch.onnx.export(
            model,
            (torch.full((1, model.beams), 5.0),),
            str(path),
            input_names=["ranges"],
            output_names=["command"],
            opset_version=17,
            dynamo=False,
        )
    return path


class OnnxLidarPolicy:
    """The exported TinyLidarNet in onnxruntime: `steering(ranges) -> rad`."""

    def __init__(self, path: Path):
        import onnxruntime as ort

        from runtime.inference import session_options

        self.session = ort.InferenceSession(str(path), session_options(1), providers=["CPUExecutionProvider"])

    def steering(self, ranges: np.ndarray) -> float:
        (command,) = self.session.run(None, {"ranges": ranges.astype(np.float32)[None]})
        return float(command[0, 0])


def drive_lidar(
    track,
    policy: OnnxLidarPolicy,
    laps: float = 2.0,
    duty: float = TRAINING_DUTY,
    seed: int = 0,
    timeout_s: float | None = None,
):
    """Closed loop in the simulator harness of `edge-run --sim` (same car, world, obstacles,
    crash and lap accounting): scan → policy → servo at 30 Hz. Returns the SimReport."""
    from edge.sim.camera_model import CameraModel
    from edge.sim.simulation import Simulation

    timeout_s = timeout_s or 3 * laps * track.length_m / 0.9 + 30
    with Simulation(track, CameraModel(width=64, height=48), laps=laps, seed=seed) as sim:
        steering = sim.steering_settings
        report = sim.report
        while not report.crashed and report.laps < laps and sim.car.time_s < timeout_s:
            angle = policy.steering(sim.world.lidar(sim.car.state))
            sim.car.command(servo=steering.servo_for(angle), duty=duty)
            sim.advance(1 / 30)
            report.frames += 1
        return report


def save_recordings(path: Path, recordings) -> None:
    arrays = {}
    for index, (scans, labels, speeds) in enumerate(recordings):
        arrays.update({f"scans_{index}": scans, f"steering_{index}": labels, f"speed_{index}": speeds})
    np.savez_compressed(path, **arrays)


def load_recordings(path: Path):
    with np.load(path) as data:
        count = len([key for key in data.files if key.startswith("scans_")])
        return [(data[f"scans_{i}"], data[f"steering_{i}"], data[f"speed_{i}"]) for i in range(count)]


def write_facts(path: Path, training: LidarTraining, tracks: list[str]) -> None:
    path.write_text(
        json.dumps({"tracks": tracks, "val_loss": training.val_loss, "history": training.history}, indent=2)
    )
