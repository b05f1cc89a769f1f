"""The steering range a servo mapping reaches (servo = gain · angle + offset, clamped to
[servo_min, servo_max]), and the F1TENTH car's mapping: the default car's, which the car's
config (`runtime.config.SteeringSettings`) starts from and export gives a model whose checkpoint
does not say which car drove its data."""

from __future__ import annotations

# F1TENTH's Traxxas steering servo through the VESC.
F1TENTH_SERVO_GAIN, F1TENTH_SERVO_OFFSET = -1.2135, 0.5304
F1TENTH_SERVO_MIN, F1TENTH_SERVO_MAX = 0.15, 0.85


def steering_range(gain: float, offset: float, servo_min: float, servo_max: float) -> tuple[float, float]:
    """(low, high) rad: the angles the servo range reaches (F1TENTH: −0.263 … +0.313)."""
    ends = sorted((servo - offset) / gain for servo in (servo_min, servo_max))
    return round(ends[0], 4), round(ends[1], 4)


F1TENTH_STEERING_RAD = steering_range(
    F1TENTH_SERVO_GAIN, F1TENTH_SERVO_OFFSET, F1TENTH_SERVO_MIN, F1TENTH_SERVO_MAX
)
