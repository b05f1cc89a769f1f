"""The expert driver: pure pursuit on the centreline, with a human-like lag and noise; and its
perturbed drives, the one generator behind the camera episodes (`edge.sim.generate`) and the
LiDAR scans (`edge.baselines`).

The car does not drive the expert's command exactly: a slow random perturbation (an
Ornstein-Uhlenbeck process, `perturbation_rad` standard deviation) is added to what reaches the
servo, while the label stays the expert's own command. The car then wanders off the centreline
and the data shows how the expert steers back (noise injection as in DART, Laskey et al. 2017);
a model trained on perfect centreline drives alone never sees a recovery.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from edge.sim.car import Car, CarParameters, CarState
from edge.sim.progress import Progress, start_state
from edge.sim.track import Track
from runtime.config import SteeringSettings
from runtime.gamepad import PadState

# The speed every training drive of the simulator is driven at (0.9 m/s at the car model's 10 m/s
# per unit duty; the paper's human driver held ≤ 0.9 m/s): the one place the simulator, the data
# generation, the baselines and the study take it from. `edge-run --sim` is told it (`--duty`).
TRAINING_DUTY = 0.09


class PurePursuit:
    """`steering(state) -> rad`: the arc through a point `lookahead_m` ahead on the
    centreline; a first-order lag (`lag_s`) and Gaussian noise make it drive like a person."""

    def __init__(
        self,
        track: Track,
        lookahead_m: float = 0.7,
        wheelbase_m: float = 0.33,
        limits_rad: tuple[float, float] | None = None,
        lag_s: float = 0.1,
        noise_rad: float = 0.01,
        seed: int = 0,
    ):
        self.track, self.lookahead_m, self.wheelbase_m = track, lookahead_m, wheelbase_m
        # What the car can turn (its servo calibration, the one owner): the expert asks no more.
        self.limits_rad = limits_rad or SteeringSettings().limits_rad
        self.lag_s, self.noise_rad = lag_s, noise_rad
        self.rng = np.random.default_rng(seed)
        self._output = 0.0

    def steering(self, state: CarState, dt: float) -> float:
        s, _, _ = self.track.project((state.x, state.y))
        target = self.track.point_at(s + self.lookahead_m)
        dx, dy = target[0] - state.x, target[1] - state.y
        alpha = np.arctan2(dy, dx) - state.yaw
        distance = max(np.hypot(dx, dy), 1e-6)
        wanted = np.arctan2(2 * self.wheelbase_m * np.sin(alpha), distance)
        wanted = float(np.clip(wanted + self.rng.normal(0, self.noise_rad), *self.limits_rad))
        blend = 1 - np.exp(-dt / self.lag_s) if self.lag_s > 0 else 1.0
        self._output += (wanted - self._output) * blend
        return self._output


class PerturbedExpert:
    """The expert's command (the label) and what reaches the servo: the command plus an
    Ornstein-Uhlenbeck perturbation of standard deviation `perturbation_rad`."""

    def __init__(
        self, track: Track, seed: int, dt: float, perturbation_rad: float, perturbation_time_s: float
    ):
        self.expert = PurePursuit(track, seed=seed)
        self.rng = np.random.default_rng(seed + 1000)
        self.dt, self.sigma = dt, perturbation_rad
        self.decay = np.exp(-dt / perturbation_time_s)
        self.perturbation = 0.0

    def commands(self, car: Car) -> tuple[float, float]:
        """(label, executed) wheel angles in rad for the car where it is now."""
        angle = self.expert.steering(car.state, self.dt)
        self.perturbation = self.decay * self.perturbation + np.sqrt(1 - self.decay**2) * self.rng.normal(
            0, self.sigma
        )
        return angle, angle + self.perturbation


class ExpertDrive:
    """The perturbed expert driving `track` at a constant `duty`, step by step (`steps`); the
    car, its progress and the times laps began (`lap_starts_s`) are there to read."""

    def __init__(
        self,
        track: Track,
        duty: float = TRAINING_DUTY,
        dt: float = 1 / 30,
        seed: int = 0,
        perturbation_rad: float = 0.06,
        perturbation_time_s: float = 0.6,
    ):
        self.track, self.duty, self.dt = track, duty, dt
        self.steering = SteeringSettings()
        self.car = Car(start_state(track), CarParameters(), self.steering)
        self.expert = PerturbedExpert(track, seed, dt, perturbation_rad, perturbation_time_s)
        self.progress = Progress(track, self.car.state, self.car.parameters.half_width_m)
        self.lap_starts_s = [0.0]

    @property
    def speed_m_s(self) -> float:
        return self.duty * self.car.parameters.speed_per_duty_m_s

    def steps_for(self, laps: float) -> int:
        """Steps that `laps` laps take at the drive's speed."""
        return int(laps * self.track.length_m / self.speed_m_s / self.dt)

    def steps(self, count: int) -> Iterator[tuple[float, float]]:
        """Yields (label, executed) wheel angles for the car where it is (render or scan it
        then); then sends the executed angle to the servo and moves on by `dt`. Ends after
        `count` steps or at a crash."""
        car, progress = self.car, self.progress
        for _ in range(count):
            label, executed = self.expert.commands(car)
            yield label, executed
            car.command(servo=self.steering.servo_for(executed), duty=self.duty)
            car.advance(self.dt)
            completed = len(progress.lap_times_s)
            progress.update(car.state, car.time_s)
            if progress.crashed:
                return
            if len(progress.lap_times_s) > completed:
                self.lap_starts_s.append(car.time_s)


HEADING_LIMIT_RAD = 0.6  # the expert also takes over when the car heads this far off the track's way
HAND_BACK_S = 0.5  # and holds the wheel at least this long, until the car is back near the centreline


class Takeover:
    """The expert beside a model's drive (DAgger): its label for each state the car is in (the
    training drives' pure pursuit, without their noise) and, like a person with the override,
    the wheel: it takes over where the car strays past `limit_m` from the centreline or heads
    off the track's way by more than HEADING_LIMIT_RAD, and hands back once the car is within a
    third of that and heading along the track, after at least HAND_BACK_S. `observe` once per
    frame, in order (the pursuit's lag carries over)."""

    def __init__(self, track: Track, limit_m: float, limits_rad: tuple[float, float], seed: int = 0):
        self.track, self.limit_m = track, limit_m
        self.pursuit = PurePursuit(track, limits_rad=limits_rad, noise_rad=0.0, seed=seed)
        self.label, self.taking_over = 0.0, False
        self._since_s = 0.0

    def observe(self, state: CarState, time_s: float, dt: float) -> float:
        """The label for the car where it is now; decides whether the expert holds the wheel."""
        self.label = self.pursuit.steering(state, dt)
        s, lateral, _ = self.track.project((state.x, state.y))
        heading = abs((state.yaw - self.track.heading_at(s) + np.pi) % (2 * np.pi) - np.pi)
        if not self.taking_over and (abs(lateral) > self.limit_m or heading > HEADING_LIMIT_RAD):
            self.taking_over, self._since_s = True, time_s
        elif (self.taking_over and time_s - self._since_s >= HAND_BACK_S
              and abs(lateral) < self.limit_m / 3 and heading < HEADING_LIMIT_RAD / 3):  # fmt: skip
            self.taking_over = False
        return self.label


class ExpertPad:
    """The expert as the loop's gamepad (`run_session(gamepad=...)`): the dead-man held, the
    override while it takes over, its label as the stick; full throttle (the configured speed).
    The dead-man is up at the first poll and held from the second, as a person arms the car."""

    def __init__(self, expert: Takeover):
        self.expert = expert
        self._pressed = False  # a dead-man held since the start does not arm: pressed after it

    def __enter__(self) -> ExpertPad:
        return self

    def __exit__(self, *exc) -> None:
        pass

    def poll(self) -> PadState:
        expert, held, self._pressed = self.expert, self._pressed, True
        return PadState(held, expert.taking_over and held, expert.label, 1.0 if held else 0.0)
