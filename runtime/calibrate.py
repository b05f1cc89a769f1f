"""`edge-calibrate`: the car's steering and speed, measured with a person, written into car.toml
(`[steering]`, `[speed]`) with its comments kept.

    edge-calibrate --config /etc/edge/car.toml [--port /dev/sensors/vesc] [--duty 0.05]

With the wheels off the ground: centre the servo with the arrow keys, find the two end stops
(which also gives the sign of the gain). Then on the floor: push the car round a full circle by
hand with the wheels at full left and type its diameter (steering angle per servo unit), and
drive a straight line by holding the space bar and type the distance (ERPM per m/s, from the
VESC's own ERPM). The motor stays at zero duty but in that last step, and only while the space
bar is held (each key repeat keeps it going for HOLD_S). The servo is commanded all along, so
the watchdog and the guard keep their watch; Ctrl-C or q stop everything.
"""

from __future__ import annotations

import argparse
import math
import os
import select
import sys
import termios
import time
import tty
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

from runtime.config import load_config
from runtime.errors import ConfigError, RuntimeFault
from runtime.vesc import Vesc, check_vesc_timeout
from runtime.watchdog import Watchdog

TICK_S = 0.02  # commands at 50 Hz
HOLD_S, FIRST_HOLD_S = 0.25, 0.6  # each space key drives this long (the first: a key's repeat delay)
FINE, COARSE = 0.005, 0.05
KEYS = {"\x1b[D": "left", "\x1b[C": "right", "[": "coarse left", "]": "coarse right", "\n": "enter",
        "\r": "enter", " ": "space", "q": "quit", "\x7f": "backspace", "\x08": "backspace"}  # fmt: skip


class Quit(Exception):
    """The person asked to stop (q or Ctrl-C)."""


@dataclass
class Result:
    servo_offset: float
    servo_min: float
    servo_max: float
    servo_gain: float
    erpm_per_m_s: float


class Terminal:
    """Single keys without Enter, from a terminal in cbreak mode (restored on exit)."""

    def __init__(self, stream=sys.stdin, out=sys.stdout):
        self.fd, self.out = stream.fileno(), out

    def __enter__(self) -> Terminal:
        self._saved = termios.tcgetattr(self.fd)
        tty.setcbreak(self.fd)
        self._pending = ""
        return self

    def __exit__(self, *exc) -> None:
        termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)

    def say(self, text: str, end: str = "\n") -> None:
        self.out.write(text + end)
        self.out.flush()

    def key(self, timeout_s: float) -> str | None:
        """The next key within `timeout_s` (arrows as "left"/"right"), or None. Keys typed
        faster than they are read come one at a time."""
        if not self._pending and select.select([self.fd], [], [], timeout_s)[0]:
            self._pending += os.read(self.fd, 64).decode("utf-8", "replace")
        if not self._pending:
            return None
        size = 3 if self._pending.startswith("\x1b[") and len(self._pending) >= 3 else 1
        data, self._pending = self._pending[:size], self._pending[size:]
        if data == "\x03":
            raise Quit
        return KEYS.get(data, data)


class Calibration:
    """The five steps; `tick()` keeps commanding the servo while a step waits for the person."""

    def __init__(self, vesc: Vesc, terminal: Terminal, centre: float, duty: float, wheelbase_m: float):
        self.vesc, self.terminal, self.duty, self.wheelbase_m = vesc, terminal, duty, wheelbase_m
        self.position = centre

    def tick(self, moving: bool = False) -> None:
        self.vesc.beat(driving=moving)  # the guard hears it before the command goes out
        self.vesc.send(self.position, duty=self.duty, moving=moving)

    def wait_key(self, moving: bool = False) -> str | None:
        key = self.terminal.key(TICK_S)
        self.tick(moving)
        if key == "quit":
            raise Quit
        return key

    def move_servo(self, title: str) -> float:
        """Arrows move the servo, Enter takes the position."""
        self.terminal.say(f"{title} ←/→ move the servo by {FINE}, [ and ] by {COARSE}; Enter when there.")
        shown = None
        while True:
            key = self.wait_key()
            step = {"left": -FINE, "right": FINE, "coarse left": -COARSE, "coarse right": COARSE}.get(key)
            if step:
                self.position = round(min(max(self.position + step, 0.0), 1.0), 4)
            if key == "enter":
                self.terminal.say(f"  servo {self.position:.3f}")
                return self.position
            if self.position != shown:
                self.terminal.say(f"  servo {self.position:.3f}", end="\r")
                shown = self.position

    def read_number(self, prompt: str, default: float | None = None) -> float:
        """A number typed and Enter, while the servo stays commanded (no blocking input())."""
        suffix = f" [{default}]" if default is not None else ""
        self.terminal.say(f"{prompt}{suffix}: ", end="")
        typed = ""
        while True:
            key = self.wait_key()
            if key == "enter":
                if not typed and default is not None:
                    self.terminal.say("")
                    return default
                try:
                    value = float(typed)
                    if value > 0:
                        self.terminal.say("")
                        return value
                except ValueError:
                    pass
                self.terminal.say(f"\n  {typed!r} is not a positive number in metres; again: ", end="")
                typed = ""
            elif key == "backspace":
                typed = typed[:-1]
                self.terminal.say("\b \b", end="")
            elif key and len(key) == 1 and (key.isdigit() or key == "."):
                typed += key
                self.terminal.say(key, end="")

    def drive_by_hand(self) -> tuple[float, float]:
        """Hold space to drive at `duty`; Enter when done. (seconds driven, ∫ERPM dt in
        ERPM·s)."""
        say = self.terminal.say
        say(
            f"  Hold the space bar to drive at duty {self.duty} (let go: it stops). "
            "Enter when you have stopped."
        )
        vesc = self.vesc
        vesc.allow_motion(vesc.stops)  # only while the space bar is held, below
        until_s, driven_s, erpm_s = 0.0, 0.0, 0.0
        last_s = time.monotonic()
        while True:
            key = self.terminal.key(TICK_S)
            now = time.monotonic()
            if key == "quit":
                raise Quit
            if key == "space":
                until_s = max(until_s, now + (HOLD_S if until_s > now else FIRST_HOLD_S))
            moving = now < until_s
            self.tick(moving)
            values = vesc.reports.values
            if moving and values is not None and now - vesc.reports.values_s < 0.5:
                erpm_s += abs(values.erpm) * (now - last_s)
                driven_s += now - last_s
            last_s = now
            if key == "enter" and not moving:
                vesc.stop("calibration: the speed step ended")
                say(
                    f"  drove {driven_s:.2f} s: {erpm_s:.1f} ERPM·s "
                    f"({erpm_s / 60:.1f} electrical revolutions)"
                )
                return driven_s, erpm_s

    def run(self) -> Result:
        say = self.terminal.say
        say("Step 1/5, wheels off the ground: the wheels straight ahead.")
        centre = self.move_servo("")
        say("Step 2/5: full left, as far as the wheels turn before the servo strains.")
        left = self.move_servo("")
        say("Step 3/5: full right, likewise.")
        right = self.move_servo("")
        if not (min(left, right) < centre < max(left, right)):
            raise ConfigError(
                f"the centre {centre:.3f} is not between the end stops {left:.3f} and {right:.3f}"
            )
        self.position = left
        say("Step 4/5, on the floor: the wheels stay at full left. Push the car round a full circle by hand")
        say("  and measure the circle the middle of the rear axle traces.")
        diameter = self.read_number("  Its diameter in metres")
        wheelbase = self.read_number("  The wheelbase (front to rear axle) in metres", self.wheelbase_m)
        left_rad = math.atan(wheelbase / (diameter / 2))  # kinematic bicycle: R = L / tan(δ)
        gain = (left - centre) / left_rad  # a positive angle steers left
        self.position = centre
        say("Step 5/5, on the floor, a clear straight line of a few metres ahead.")
        driven_s, erpm_s = self.drive_by_hand()
        if driven_s < 0.5:
            raise ConfigError(
                f"the car drove {driven_s:.2f} s; hold the space bar longer (and check the VESC answers)"
            )
        distance = self.read_number("  The distance it drove, in metres")
        return Result(centre, min(left, right), max(left, right), gain, erpm_s / distance)


def write_config(path: Path, result: Result) -> None:
    """The results into `path`, every other line and comment as it was."""
    import tomlkit

    document = tomlkit.parse(path.read_text())
    steering = document.setdefault("steering", tomlkit.table())
    for key in ("servo_offset", "servo_min", "servo_max", "servo_gain"):
        steering[key] = round(getattr(result, key), 4)
    document.setdefault("speed", tomlkit.table())["erpm_per_m_s"] = round(result.erpm_per_m_s, 1)
    partial = path.with_name(path.name + ".partial")
    partial.write_text(tomlkit.dumps(document))
    load_config(partial)  # what was measured must be a valid config before it replaces one
    partial.replace(path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="edge-calibrate", description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=Path("/etc/edge/car.toml"), help="car.toml to update")
    parser.add_argument("--port", help="VESC serial port (default: vesc.port of the config)")
    parser.add_argument(
        "--duty", type=float, default=0.05, help="duty of the speed step (at most safety.max_duty)"
    )
    parser.add_argument("--wheelbase", type=float, default=0.33, help="the car's wheelbase in metres")
    args = parser.parse_args(argv)
    try:
        config = load_config(args.config)
        if not 0 < args.duty <= config.safety.max_duty:
            raise ConfigError(
                f"--duty {args.duty}: allowed above 0 and at most safety.max_duty = {config.safety.max_duty}"
            )
        vesc = Vesc(args.port or config.vesc.port, config.steering, config.speed, config.vesc.baud,
                    guard_stale_ms=config.safety.stale_ms, values_hz=20.0)  # fmt: skip
        with ExitStack() as stack:
            terminal = stack.enter_context(Terminal())
            stack.enter_context(vesc)
            # The motor turns below: the VESC's own timeout must hold it if this computer hangs.
            lifted = config.safety.beyond_caps.get("vesc_timeout", "")
            check_vesc_timeout(vesc, terminal.say, terminal.say, lifted)
            stack.enter_context(Watchdog(vesc, config.safety.stale_ms))
            terminal.say(__doc__.split("\n\n")[2].replace("\n", " "))
            calibration = Calibration(vesc, terminal, config.steering.servo_offset, args.duty, args.wheelbase)
            result = calibration.run()
            terminal.say(
                f"servo_offset {result.servo_offset:.4f}, servo_min {result.servo_min:.4f}, servo_max "
                f"{result.servo_max:.4f}, servo_gain {result.servo_gain:.4f}, "
                f"erpm_per_m_s {result.erpm_per_m_s:.1f}"
            )
            terminal.say(f"Write these into {args.config}? [y/N] ", end="")
            answer = None
            while answer is None:
                answer = calibration.wait_key()
        if answer.lower() != "y":
            print("\nnothing written")
            return 1
        write_config(args.config, result)
        print(f"\nwrote {args.config}")
        return 0
    except Quit:
        print("\nedge-calibrate: stopped; nothing written", file=sys.stderr)
        return 1
    except RuntimeFault as error:
        print(f"\nedge-calibrate: error: {error}", file=sys.stderr)
        return error.exit_code


if __name__ == "__main__":
    sys.exit(main())
