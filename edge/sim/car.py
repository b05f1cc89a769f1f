"""A 1/10-scale car: kinematic bicycle, first-order motor lag, servo and ERPM read through the
car's configured mapping (`runtime.config`'s steering and speed settings, the one owner), and
an actuation delay."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from runtime.config import SpeedSettings, SteeringSettings


@dataclass
class CarParameters:
    wheelbase_m: float = 0.33
    motor_time_constant_s: float = 0.2
    speed_per_duty_m_s: float = 10.0  # steady-state speed at duty 1.0 (0.05 → 0.5 m/s)
    actuation_delay_s: float = 0.0
    half_width_m: float = 0.15  # for collisions with the walls


@dataclass
class CarState:
    x: float
    y: float
    yaw: float
    speed_m_s: float = 0.0
    steering_rad: float = 0.0


class Car:
    """`command(servo, duty=None, erpm=None)` queues what the VESC received; `advance(dt)`
    moves the car. Commands take effect after `actuation_delay_s`. The servo and ERPM mean
    what the car's settings say they mean (the runtime maps with the same settings)."""

    def __init__(
        self,
        state: CarState,
        parameters: CarParameters,
        steering: SteeringSettings,
        speed: SpeedSettings | None = None,
    ):
        self.state, self.parameters = state, parameters
        self.steering_settings = steering
        self.speed_settings = speed or SpeedSettings()
        self._pending: deque = deque()
        self._servo = steering.neutral_servo
        self._target_speed = 0.0
        self.time_s = 0.0

    def steering_for(self, servo: float) -> float:
        """The wheel angle a servo position gives, within the car's range (its calibration's:
        `SteeringSettings.limits_rad`, as on the real car)."""
        return float(np.clip(self.steering_settings.angle_for(servo), *self.steering_settings.limits_rad))

    def command(
        self, servo: float | None = None, duty: float | None = None, erpm: float | None = None
    ) -> None:
        due = self.time_s + self.parameters.actuation_delay_s
        self._pending.append((due, servo, duty, erpm))

    def advance(self, dt: float) -> None:
        p, state = self.parameters, self.state
        while self._pending and self._pending[0][0] <= self.time_s + 1e-12:
            _, servo, duty, erpm = self._pending.popleft()
            if servo is not None:
                self._servo = servo
            if duty is not None:
                self._target_speed = duty * p.speed_per_duty_m_s
            if erpm is not None:
                self._target_speed = erpm / self.speed_settings.erpm_per_m_s
        state.steering_rad = self.steering_for(self._servo)
        state.speed_m_s += (self._target_speed - state.speed_m_s) * (
            1 - np.exp(-dt / p.motor_time_constant_s)
        )
        state.x += state.speed_m_s * np.cos(state.yaw) * dt
        state.y += state.speed_m_s * np.sin(state.yaw) * dt
        state.yaw += state.speed_m_s / p.wheelbase_m * np.tan(state.steering_rad) * dt
        self.time_s += dt
