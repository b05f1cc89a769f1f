"""Driving a car on a track in simulated time: progress, laps and crashes."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from edge.sim.car import Car, CarParameters, CarState
from edge.sim.track import Track
from runtime.config import SpeedSettings, SteeringSettings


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
    crash (the car's side touches a wall), after `duration_s`, or after `stop_after_laps`."""
    steering = steering or SteeringSettings()
    parameters = parameters or CarParameters()
    car = Car(state or start_state(track), parameters, steering, SpeedSettings())
    start_s, _, _ = track.project((car.state.x, car.state.y))
    previous_s, unwrapped = start_s, 0.0
    limit = track.width_m / 2 - parameters.half_width_m
    trajectory, angles = [], []
    crash = None
    for _ in range(int(round(duration_s / dt))):
        angle = steer(car.state, dt)
        servo = min(
            max(steering.servo_gain * angle + steering.servo_offset, steering.servo_min), steering.servo_max
        )
        car.command(servo=servo, duty=duty)
        car.advance(dt)
        s, lateral, _ = track.project((car.state.x, car.state.y))
        step = (s - previous_s + track.length_m / 2) % track.length_m - track.length_m / 2
        unwrapped += step
        previous_s = s
        trajectory.append((car.state.x, car.state.y, car.state.yaw))
        angles.append(car.state.steering_rad)
        if abs(lateral) > limit:
            crash = ((car.state.x, car.state.y), s)
            break
        if stop_after_laps is not None and unwrapped / track.length_m >= stop_after_laps:
            break
    return DriveResult(
        trajectory=np.array(trajectory),
        steering_rad=np.array(angles),
        laps=unwrapped / track.length_m,
        crashed=crash is not None,
        crash_position=crash[0] if crash else None,
        crash_s=crash[1] if crash else None,
        time_s=car.time_s,
    )
