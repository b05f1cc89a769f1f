"""A person on a gamepad or steering wheel (Linux input events, read with python-evdev).

With a model, the gamepad is the person's hand on the car: the model drives only while the
dead-man button is held (the F1TENTH convention), and the stick moved past a deadzone, or the
override button, takes steering and throttle over. Without a model it is the driver itself
(`HumanDriver`, for recording training drives). Either way its state is trusted only while it
is fresh: no event (not even a SYN report) for `teleop.stale_ms`, dropped events
(SYN_DROPPED) or a device that vanished read as "no person", and the state is read back from
the device (`EVIOCGKEY`, `EVIOCGABS`) before it counts again.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from runtime.config import TeleopSettings
from runtime.errors import GamepadError
from runtime.frames import SourceInfo

REOPEN_EVERY_S = 1.0


@dataclass(frozen=True, slots=True)
class PadState:
    deadman: bool  # the dead-man button is held (and the state is fresh)
    override: bool  # the person takes steering and throttle from the model
    steering_rad: float
    throttle: float  # the trigger, 0 … 1; 0 unless the dead-man button is held
    problem: str = ""  # why the state cannot be trusted; "" when it is fresh
    released: bool = False  # the dead-man button was up at some moment since the last poll
    drop: bool = False  # the drop button was pressed since the last poll: a bad take


NO_PERSON = PadState(False, False, 0.0, 0.0, "no gamepad state yet")


def _fraction(value: int, low: int, high: int) -> float:
    return (value - low) / (high - low) if high > low else 0.0


class Gamepad:
    """Entering the context opens the device (`settings.device`, or the `device` given: any
    object with evdev's `absinfo()`, `active_keys()` and a non-blocking `read()`) and reads its
    state; `poll()` once per loop step drains the events and returns the PadState. The stick's
    full travel either way is the car's steering range, `limits_rad` (low, high): the car's own
    (`SteeringSettings.limits_rad`, its servo range)."""

    def __init__(
        self, settings: TeleopSettings, limits_rad: tuple[float, float], device=None, clock=time.monotonic
    ):
        try:
            from evdev import ecodes
        except ImportError:
            raise GamepadError("the gamepad needs python-evdev: pip install 'edge-drive[teleop]'") from None
        self._ecodes = ecodes
        self.settings, self._given_device, self.clock = settings, device, clock
        self.limits_rad = tuple(limits_rad)
        try:
            self._steer_code = ecodes.ecodes[settings.steering_axis]
            self._throttle_code = ecodes.ecodes[settings.throttle_axis]
            self._deadman_code = ecodes.ecodes[settings.deadman_button]
            self._override_code = ecodes.ecodes[settings.override_button]
            self._drop_code = ecodes.ecodes[settings.drop_button]
        except KeyError as error:
            raise GamepadError(f"teleop: unknown input code {error}; use evdev names like ABS_X") from None
        self.device = None
        self.state = NO_PERSON
        self._reopen_at_s = 0.0
        self._drop = False

    def __enter__(self) -> Gamepad:
        self.device = self._open()
        self._resync()
        return self

    def __exit__(self, *exc) -> None:
        if self.device is not None and self._given_device is None:
            self.device.close()

    def _open(self):
        if self._given_device is not None:
            return self._given_device
        from evdev import InputDevice

        try:
            return InputDevice(self.settings.device)
        except OSError as error:
            raise GamepadError(f"teleop device {self.settings.device}: cannot open ({error})") from None

    def _resync(self) -> None:
        """Reads the device's current buttons and axes (after opening, dropped events or
        silence): events alone no longer tell the state."""
        device = self.device
        steer, throttle = device.absinfo(self._steer_code), device.absinfo(self._throttle_code)
        self._steer_range, self._throttle_range = (steer.min, steer.max), (throttle.min, throttle.max)
        self._steer_value, self._throttle_value = steer.value, throttle.value
        keys = set(device.active_keys())
        self._deadman, self._override = self._deadman_code in keys, self._override_code in keys
        self._released = not self._deadman
        self._last_event_s = self.clock()
        self._dropping = False
        self._problem = ""

    def check_source(self, info: SourceInfo) -> None:
        """A person drives from any source."""

    def poll(self) -> PadState:
        now = self.clock()
        self._released = not self._deadman  # up at any moment since the last poll
        if self.device is None:
            self._reopen(now)
        else:
            self._drain(now)
        stale_s = self.settings.stale_ms / 1000.0
        if not self._problem and stale_s and now - self._last_event_s > stale_s:
            self._problem = f"the gamepad has been silent for {(now - self._last_event_s) * 1000:.0f} ms"
        self.state = self._state(self._problem)
        self._drop = False
        return self.state

    def _drain(self, now: float) -> None:
        ecodes = self._ecodes
        try:
            events = list(self.device.read())
        except BlockingIOError:  # nothing new since the last step
            return
        except OSError as error:
            self._problem = f"the gamepad is gone ({error})"
            if self._given_device is None:
                self.device.close()
            self.device, self._reopen_at_s = None, now + REOPEN_EVERY_S
            return
        silent = bool(self._problem)
        for event in events:
            if event.type == ecodes.EV_SYN:
                if event.code == ecodes.SYN_DROPPED:
                    self._dropping = True  # the kernel's buffer overflowed: events were lost
                elif event.code == ecodes.SYN_REPORT and self._dropping:
                    self._resync()
                    self._problem = "gamepad events were dropped (SYN_DROPPED)"
                    return
                continue
            if self._dropping:
                continue
            if event.type == ecodes.EV_ABS and event.code == self._steer_code:
                self._steer_value = event.value
            elif event.type == ecodes.EV_ABS and event.code == self._throttle_code:
                self._throttle_value = event.value
            elif event.type == ecodes.EV_KEY and event.code == self._deadman_code:
                self._deadman = event.value != 0
                self._released = self._released or not self._deadman
            elif event.type == ecodes.EV_KEY and event.code == self._override_code:
                self._override = event.value != 0
            elif event.type == ecodes.EV_KEY and event.code == self._drop_code and event.value == 1:
                self._drop = True  # pressed (not held, not released)
        if events:
            if silent:
                self._resync()  # it speaks again: start from what the device says now
            self._last_event_s = now

    def _reopen(self, now: float) -> None:
        if now < self._reopen_at_s:
            return
        self._reopen_at_s = now + REOPEN_EVERY_S
        try:
            self.device = self._open()
        except GamepadError:
            return
        self._resync()

    def _state(self, problem: str) -> PadState:
        settings = self.settings
        stick = 2 * _fraction(self._steer_value, *self._steer_range) - 1  # −1 … 1
        if settings.invert_steering:
            stick = -stick
        stick = max(-1.0, min(1.0, stick))
        low, high = self.limits_rad
        steering_rad = stick * (high if stick > 0 else -low)
        if problem:
            return PadState(False, False, steering_rad, 0.0, problem)
        trigger = min(max(_fraction(self._throttle_value, *self._throttle_range), 0.0), 1.0)
        override = self._override or abs(stick) > settings.override_deadzone
        held = self._deadman
        return PadState(
            held,
            override,
            steering_rad,
            trigger if held else 0.0,
            released=self._released,
            drop=self._drop,
        )


class HumanDriver:
    """The person on the gamepad drives instead of the model: steering from the stick,
    `throttle` from the trigger (scaling the configured speed). The loop polls the gamepad
    once per step; this reads the state it found."""

    name = "gamepad"
    uses_depth = True  # a person's drive is recorded as training data: depth aligned as a model's

    def __init__(self, gamepad: Gamepad):
        self.gamepad = gamepad
        self.steering_limits_rad = gamepad.limits_rad

    def __enter__(self) -> HumanDriver:
        return self

    def __exit__(self, *exc) -> None:
        pass

    def check_source(self, info: SourceInfo) -> None:
        """A person drives from any source."""

    @property
    def throttle(self) -> float:
        return self.gamepad.state.throttle

    def step(self, frameset) -> float:
        return self.gamepad.state.steering_rad

    def reset(self) -> None:
        pass
