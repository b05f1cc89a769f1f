"""Shows that every stop path is proven by a test: each stop call in the runtime is disabled in
turn (in a copy of the sources: the file edited, the tests that cover it run, the file put
back), and the tests must fail for each one. A stop whose removal leaves the tests green is a
layer nothing proves. `make test` runs it after the suite.

    python scripts/mutate_stops.py            # all of them (about 90 s)
    python scripts/mutate_stops.py guard      # those whose name contains "guard"
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TIMEOUT_S = 180
LOOP = "tests/test_runtime_loop.py::"
GAMEPAD = "tests/test_runtime_gamepad.py::"
SESSION = "tests/test_runtime_session.py::"
VESC = "tests/test_runtime_vesc.py::"
GUARD = "tests/test_runtime_guard.py::"
CLI = "tests/test_runtime_cli.py::"
CONTROL = "tests/test_runtime_control.py::"
ARMING = "tests/test_runtime_arming.py::"


@dataclass(frozen=True)
class Mutation:
    name: str
    path: str
    original: str  # must occur exactly once in the file
    replacement: str
    tests: tuple[str, ...]


MUTATIONS = (
    Mutation(
        "the loop stops the car on its way out",
        "runtime/loop.py", 'self.vesc.stop("the loop ended")', "pass",
        (LOOP + "test_the_loop_stops_the_car_on_its_way_out_before_the_port_closes",),
    ),
    Mutation(
        "the loop stops the car on a stall",
        "runtime/loop.py", 'self.vesc.stop(f"camera stalled ({reason})")', "pass",
        (LOOP + "test_stalled_source_stops_the_car_resets_and_keeps_waiting",),
    ),
    Mutation(
        "the loop stops the car when the arming rule disarms (dead-man let go)",
        "runtime/loop.py", "vesc.stop(self.arming.reason)", "pass",
        (GAMEPAD + "test_the_model_drives_only_while_the_deadman_is_held_and_stops_within_a_frame",),
    ),
    Mutation(
        "the loop stops the car when the gamepad cannot be trusted",
        "runtime/loop.py", "self.vesc.stop(pad.problem)", "pass",
        (GAMEPAD + "test_untrustworthy_gamepad_stops_the_car_until_the_deadman_is_pressed_again",),
    ),
    Mutation(
        "the loop ends when the watchdog is gone",
        "runtime/loop.py", 'raise SafetyFault(f"{reason}; the car was stopped")', "pass",
        (LOOP + "test_the_loop_stops_when_the_watchdog_is_gone_without_a_word",),
    ),
    Mutation(
        "the loop refuses a non-finite steering angle",
        "runtime/loop.py", "raise UnsafeOutput(", "str(",
        (LOOP + "test_nan_steering_stops_the_car_and_raises",),
    ),
    Mutation(
        "the watchdog stops a stale loop",
        "runtime/watchdog.py",
        "                self.fired += 1\n                self.vesc.stop(",
        "                self.fired += 1\n                (lambda *a: None)(",
        (LOOP + "test_the_watchdog_stops_a_hung_loop",),
    ),
    Mutation(
        "the watchdog stops the car when it fails",
        "runtime/watchdog.py", "        self.vesc.stop(reason)\n", "        pass\n",
        (LOOP + "test_a_failing_watchdog_stops_the_car_itself_even_while_the_loop_hangs",),
    ),
    Mutation(
        "a signal stops the car from its handler",
        "runtime/session.py", "            vesc.stop(reason)\n", "            pass\n",
        (SESSION + "test_a_signal_stops_the_car_at_once_even_while_the_loop_is_busy",),
    ),
    Mutation(
        "a signal refuses motion at once",
        "runtime/session.py", "        vesc.refuse_motion()\n", "        pass\n",
        (SESSION + "test_a_signal_halfway_through_a_command_does_not_let_that_command_follow_the_stop",),
    ),
    Mutation(
        "the Vesc stops the car when it closes",
        "runtime/vesc.py",
        'self.final_stop_delivered = self.stop("exit")',
        "self.final_stop_delivered = True",
        (VESC + "test_leaving_the_context_stops_the_car",),
    ),
    Mutation(
        "the first bytes after a reconnect are a stop",
        "runtime/vesc.py", "port.write(self._stop_bytes)  # the first thing after reconnecting: stop", "pass",
        (VESC + "test_lost_port_reconnects_sends_a_stop_first_and_latches",),
    ),
    Mutation(
        "a write timeout puts a stop in front",
        "runtime/vesc.py",
        "self._port.write(self._stop_bytes)\n",
        "pass\n",
        (VESC + "test_a_write_timeout_discards_queued_commands_puts_the_stop_first_and_latches",),
    ),
    Mutation(
        "a VESC fault or a low battery stops the car",
        "runtime/vesc.py", "if reason:\n                self.stop(reason)", "pass",
        (VESC + "test_a_fault_or_a_low_battery_in_the_vesc_report_stops_the_car",),
    ),
    Mutation(
        "after the guard stopped the car, no command moves it",
        "runtime/vesc.py", '        self._latch("the guard stopped the car: edge-run was frozen")\n',
        "        pass\n",
        (VESC + "test_after_the_guard_stopped_the_car_no_command_moves_it",),
    ),
    Mutation(
        "a command that crossed the guard's stop is followed by a stop",
        "runtime/vesc.py", "            if moving and self._heed_guard():", "            if False:",
        (VESC + "test_a_command_that_crossed_the_guards_stop_is_followed_by_a_stop",),
    ),
    Mutation(
        "every stop latches",
        "runtime/vesc.py",
        "self._may_move = False\n        self.stops += 1",
        "self.stops += 1",
        (VESC + "test_nothing_moves_before_motion_is_allowed_and_every_stop_latches",),
    ),
    Mutation(
        "the guard stops the car when edge-run is gone",
        "runtime/guard.py",
        "_send_stop(serial_fd, stop)\n                return",
        "return",
        (GUARD + "test_the_end_of_its_pipe_sends_the_stop",
         CLI + "test_the_guard_stops_the_car_when_edge_run_dies_or_freezes"),
    ),
    Mutation(
        "the guard stops the car when edge-run freezes",
        "runtime/guard.py",
        "        if stopped_at_s is None:  # frozen while the car may move: stop it, and say so\n"
        "            _send_stop(serial_fd, stop)\n",
        "        if stopped_at_s is None:  # frozen while the car may move: stop it, and say so\n",
        (GUARD + "test_a_stale_heartbeat_while_driving_stops_the_car_and_is_counted",),
    ),
    Mutation(
        "a person's STOP stops the car",
        "runtime/control.py", "        delivered = self.vesc.stop(reason)\n", "        delivered = True\n",
        (CONTROL + "test_arm_then_stop_and_the_stop_is_on_the_wire_before_the_reply",),
    ),
    Mutation(
        "a fault disarms until a person arms again",
        "runtime/arming.py", "            if stop_reason:\n                self._disarm(stop_reason)\n",
        "            if stop_reason:\n                pass\n",
        (ARMING + "test_a_person_arms_and_every_stop_then_needs_the_person_again",
         LOOP + "test_after_the_watchdog_a_car_that_needs_a_person_stays_stopped"),
    ),
)  # fmt: skip


def run(mutation: Mutation, tree: Path) -> tuple[bool, float]:
    """(the tests failed, seconds) in the copy `tree`: True is what we want. Tests that hang
    past TIMEOUT_S did not pass either."""
    path = tree / mutation.path
    original = path.read_text()
    # (a copy: a kill halfway leaves the working tree as it was)
    if original.count(mutation.original) != 1:
        raise SystemExit(
            f"{mutation.path}: the code of '{mutation.name}' is not there once; update this script"
        )
    started = time.monotonic()
    try:
        path.write_text(original.replace(mutation.original, mutation.replacement))
        result = subprocess.run(
            [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *mutation.tests],
            cwd=tree, capture_output=True, text=True, timeout=TIMEOUT_S,
        )  # fmt: skip
        failed = result.returncode != 0
    except subprocess.TimeoutExpired:
        failed = True
    finally:
        path.write_text(original)  # whatever happened, the source is put back
    return failed, time.monotonic() - started


def copy_of_the_sources(into: Path) -> Path:
    """The packages, tests and settings, where the mutations can do no harm (run from there,
    Python imports them before the installed, editable ones)."""
    for name in ("edge", "runtime", "export", "benchmarks", "tests", "scripts", "pyproject.toml"):
        source = ROOT / name
        if source.is_dir():
            shutil.copytree(source, into / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy2(source, into / name)
    return into


def main(argv: list[str] | None = None) -> int:
    wanted = " ".join(argv if argv is not None else sys.argv[1:])
    chosen = [m for m in MUTATIONS if wanted in m.name]
    survivors = []
    print("| stop path disabled | tests fail? | s |\n|---|---|---:|", flush=True)
    with tempfile.TemporaryDirectory(prefix="mutate-stops-") as directory:
        tree = copy_of_the_sources(Path(directory))
        for mutation in chosen:
            caught, seconds = run(mutation, tree)
            print(f"| {mutation.name} | {'yes' if caught else '**NO**'} | {seconds:.0f} |", flush=True)
            if not caught:
                survivors.append(mutation.name)
    print(f"\n{len(chosen) - len(survivors)} of {len(chosen)} stop paths are proven by a failing test")
    return 1 if survivors else 0


if __name__ == "__main__":
    raise SystemExit(main())
