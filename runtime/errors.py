"""The runtime's errors: each message says what is wrong and what to do; `exit_code` is what
edge-run exits with (2: bad input, the motor was never commanded; 1: driving failed)."""

from edge.errors import EdgeError


class RuntimeFault(EdgeError):
    exit_code = 1


class ConfigError(RuntimeFault):
    exit_code = 2


class SourceError(RuntimeFault):
    """The frame source cannot be opened or failed for good."""

    exit_code = 2


class ModelError(RuntimeFault):
    """The model file cannot be used (missing, corrupt, no edge metadata)."""

    exit_code = 2


class ModelMismatch(ModelError):
    """The model's metadata does not fit what the source delivers."""


class GamepadError(RuntimeFault):
    """The gamepad (a human driver) cannot be opened or read."""

    exit_code = 2


class ActuatorError(RuntimeFault):
    """The VESC port cannot be opened."""

    exit_code = 2


class SourceStalled(RuntimeFault):
    """No fresh frameset within the timeout."""


class SourceEnded(RuntimeFault):
    """A recording played to its end."""


class UnsafeOutput(RuntimeFault):
    """The policy produced a non-finite steering angle."""


class SafetyFault(RuntimeFault):
    """A safety layer is gone (the watchdog, the guard): the car was stopped; edge-run ends."""


class RecordingFailed(RuntimeFault):
    """What was asked to be kept (the recording, the telemetry) could not be written: the car
    was stopped; edge-run ends."""
