"""Errors the runtime reports to people: each message says what is wrong and what to do."""


class RuntimeFault(Exception):
    """Base class; `exit_code` is what edge-run exits with."""

    exit_code = 1


class ConfigError(RuntimeFault):
    exit_code = 2


class SourceError(RuntimeFault):
    """The frame source cannot be opened or failed for good."""

    exit_code = 2


class SourceStalled(RuntimeFault):
    """No fresh frameset within the timeout."""


class SourceEnded(RuntimeFault):
    """A recording played to its end."""


class ModelMismatch(RuntimeFault):
    """The model's metadata does not fit what the source delivers."""

    exit_code = 2


class ActuatorError(RuntimeFault):
    exit_code = 2


class UnsafeOutput(RuntimeFault):
    """The policy produced a non-finite steering angle."""
