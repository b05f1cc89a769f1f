"""Driving a car on a track in simulated time: progress, laps and crashes."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from edge.sim.car import Car, CarParameters, CarState
from edge.sim.track import Track
from runtime.config import SteeringSettings


@dataclass
class DriveResult:
    trajectory: np.ndarray  # [N, 3] x, y, yaw
    steering_rad: np.ndarray  # [N] commanded wheel angle
    laps: float  # progress along the centreline in laps (negative: the wrong way)
    crashed: bool
    crash_position: tuple[float, float] | None
    crash_s: float | None  # arc length of the crash along the centreline
    time_s: float


def start_state(track: Track, s: float = 0.0) -> CarState:
    x, y = track.point_at(s)
    return CarState(float(x), float(y), track.heading_at(s))


class Progress:
    """Laps driven along the centreline (unwrapped; negative the wrong way round), lap times,
    and the crash: the car's side touching a wall."""

    def __init__(self, track: Track, state: CarState, half_width_m: float):
        self.track = track
        self.limit_m = track.width_m / 2 - half_width_m
        self._previous_s = track.project((state.x, state.y))[0]
        self._unwrapped = 0.0
        self._lap_started_s = 0.0
        self.laps = 0.0
        self.lap_times_s: list[float] = []
        self.crash_position: tuple[float, float] | None = None
        self.crash_s: float | None = None

    @property
    def crashed(self) -> bool:
        return self.crash_position is not None

    def update(self, state: CarState, time_s: float, blocked: bool = False) -> None:
        """After each step; `blocked`: the car touched an obstacle (a crash as well)."""
        track = self.track
        s, lateral, _ = track.project((state.x, state.y))
        self._unwrapped += (s - self._previous_s + track.length_m / 2) % track.length_m - track.length_m / 2
        self._previous_s = s
        laps = self._unwrapped / track.length_m
        if laps > 0 and int(laps) > int(self.laps):
            self.lap_times_s.append(time_s - self._lap_started_s)
            self._lap_started_s = time_s
        self.laps = laps
        if (blocked or abs(lateral) > self.limit_m) and not self.crashed:
            self.crash_position, self.crash_s = (state.x, state.y), s


def drive(
    track: Track,
    steer: Callable[[CarState, float], float],
    duty: float,
    duration_s: float,
    dt: float = 1 / 30,
    state: CarState | None = None,
    parameters: CarParameters | None = None,
    steering: SteeringSettings | None = None,
    stop_after_laps: float | None = None,
) -> DriveResult:
    """Steps the car at `dt`: `steer(state, dt)` gives the wheel angle, sent as the servo
    position of the configured mapping (as the runtime would); constant `duty`. Ends at a
    crash, after `duration_s`, or after `stop_after_laps`."""
    steering = steering or SteeringSettings()
    parameters = parameters or CarParameters()
    car = Car(state or start_state(track), parameters, steering)
    progress = Progress(track, car.state, parameters.half_width_m)
    trajectory, angles = [], []
    for _ in range(int(round(duration_s / dt))):
        car.command(servo=steering.servo_for(steer(car.state, dt)), duty=duty)
        car.advance(dt)
        progress.update(car.state, car.time_s)
        trajectory.append((car.state.x, car.state.y, car.state.yaw))
        angles.append(car.state.steering_rad)
        if progress.crashed or (stop_after_laps is not None and progress.laps >= stop_after_laps):
            break
    return DriveResult(
        trajectory=np.array(trajectory),
        steering_rad=np.array(angles),
        laps=progress.laps,
        crashed=progress.crashed,
        crash_position=progress.crash_position,
        crash_s=progress.crash_s,
        time_s=car.time_s,
    )
