"""A human driver: steering and throttle from a gamepad or steering wheel, read with
python-evdev (Linux input events), in place of the model. Used to record training drives.

It fits the loop like a policy: `step(frameset) -> steering_rad`, and `throttle` in [0, 1]
scales the configured speed. The throttle is 0 unless the dead-man button is held, so
letting go of the pad stops the car.
"""

from __future__ import annotations

from runtime.config import TeleopSettings
from runtime.errors import GamepadError
from runtime.frames import SourceInfo


def _axis_fraction(value: int, low: int, high: int) -> float:
    return (value - low) / (high - low) if high > low else 0.0


class Gamepad:
    """A human driver. Entering the context opens the input device (`settings.device`, or the
    `device` given: any object with evdev's `absinfo()` and non-blocking `read()`)."""

    name = "gamepad"

    def __init__(self, settings: TeleopSettings, device=None):
        try:
            from evdev import ecodes
        except ImportError:
            raise GamepadError("teleop needs python-evdev: pip install 'edge-drive[teleop]'") from None
        self._ecodes = ecodes
        self.settings, self._given_device = settings, device
        try:
            self._steer_code = ecodes.ecodes[settings.steering_axis]
            self._throttle_code = ecodes.ecodes[settings.throttle_axis]
            self._deadman_code = ecodes.ecodes[settings.deadman_button]
        except KeyError as error:
            raise GamepadError(f"teleop: unknown input code {error}; use evdev names like ABS_X") from None
        self.throttle = 0.0

    def __enter__(self) -> Gamepad:
        device = self._given_device
        if device is None:
            from evdev import InputDevice

            try:
                device = InputDevice(self.settings.device)
            except OSError as error:
                raise GamepadError(f"teleop device {self.settings.device}: cannot open ({error})") from None
        self.device = device
        steer, throttle = device.absinfo(self._steer_code), device.absinfo(self._throttle_code)
        self._steer_range = (steer.min, steer.max)
        self._throttle_range = (throttle.min, throttle.max)
        self._steer_value = (steer.min + steer.max) / 2
        self._throttle_value = throttle.min
        self._deadman = False
        return self

    def __exit__(self, *exc) -> None:
        if self._given_device is None:
            self.device.close()

    def check_source(self, info: SourceInfo) -> None:
        """A person drives from any source."""

    def _drain(self) -> None:
        ecodes = self._ecodes
        try:
            events = list(self.device.read())
        except BlockingIOError:  # nothing new since the last frame
            return
        except OSError as error:
            raise GamepadError(f"teleop device {self.settings.device} is gone ({error})") from None
        for event in events:
            if event.type == ecodes.EV_ABS and event.code == self._steer_code:
                self._steer_value = event.value
            elif event.type == ecodes.EV_ABS and event.code == self._throttle_code:
                self._throttle_value = event.value
            elif event.type == ecodes.EV_KEY and event.code == self._deadman_code:
                self._deadman = event.value != 0

    def step(self, frameset) -> float:
        self._drain()
        stick = 2 * _axis_fraction(self._steer_value, *self._steer_range) - 1  # −1 … 1
        if self.settings.invert_steering:
            stick = -stick
        fraction = _axis_fraction(self._throttle_value, *self._throttle_range)
        self.throttle = min(max(fraction, 0.0), 1.0) if self._deadman else 0.0
        return max(-1.0, min(1.0, stick)) * self.settings.max_steering_rad

    def reset(self) -> None:
        self.throttle = 0.0
