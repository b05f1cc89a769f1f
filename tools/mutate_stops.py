"""Shows that every stop path and safety refusal is proven by a test: each is disabled in turn
(in a copy of the sources: the file edited, the tests run, the file put back), and the tests
must fail for each one. The named tests run first (fast when they catch it); when they pass,
the whole safety set runs (every runtime test and the metadata fuzz), so a mutation counts as
a survivor only when no safety test at all catches it. A run that times out is not "caught"
unless the mutation says why a hang is the expected failure. `make test` runs it after the
suite.

    python -m tools.mutate_stops            # all of them (a few minutes)
    python -m tools.mutate_stops guard      # those whose name contains "guard"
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
TIMEOUT_S = 240
LOOP = "tests/test_runtime_loop.py::"
GAMEPAD = "tests/test_runtime_gamepad.py::"
SESSION = "tests/test_runtime_session.py::"
VESC = "tests/test_runtime_vesc.py::"
GUARD = "tests/test_runtime_guard.py::"
CLI = "tests/test_runtime_cli.py::"
CONTROL = "tests/test_runtime_control.py::"
ARMING = "tests/test_runtime_arming.py::"
DASHBOARD = "tests/test_runtime_dashboard.py::"
CONFIG = "tests/test_runtime_config.py::"
METADATA = "tests/test_metadata.py::"
# What "the whole safety set" is: every test of the car's runtime and of what a model file may say.
SAFETY_TESTS = tuple(
    sorted(str(path.relative_to(ROOT)) for path in (ROOT / "tests").glob("test_runtime_*.py"))
) + ("tests/test_metadata.py",)


@dataclass(frozen=True)
class Mutation:
    name: str
    path: str
    original: str  # must occur exactly once in the file
    replacement: str
    tests: tuple[str, ...]  # the tests meant to catch it (the safety set runs after them)
    hangs: str = ""  # why a run that times out has caught it (a test that waits for a stop forever)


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
        "runtime/vesc_link.py", "port.write(self.stop_bytes)  # the first thing after reconnecting: stop", "pass",
        (VESC + "test_lost_port_reconnects_sends_a_stop_first_and_latches",),
    ),
    Mutation(
        "a write timeout puts a stop in front",
        "runtime/vesc_link.py",
        "self.port.reset_output_buffer()\n                self.port.write(self.stop_bytes)\n",
        "self.port.reset_output_buffer()\n",
        (VESC + "test_a_write_timeout_discards_queued_commands_puts_the_stop_first_and_latches",),
    ),
    Mutation(
        "a VESC fault or a low battery stops the car",
        "runtime/vesc_reader.py", "if reason:\n                self.on_fault(reason)", "pass",
        (VESC + "test_a_fault_or_a_low_battery_in_the_vesc_report_stops_the_car",),
    ),
    Mutation(
        "after the guard stopped the car, no command moves it",
        "runtime/vesc_guard.py", '        self._latch("the guard stopped the car: edge-run was frozen")\n',
        "        pass\n",
        (VESC + "test_after_the_guard_stopped_the_car_no_command_moves_it",),
    ),
    Mutation(
        "a command that crossed the guard's stop is followed by a stop",
        "runtime/vesc.py", "            if moving and self.guard.heed():", "            if False:",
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
        "[0] + 1)\n            _send_stop(serial_fd, stop)\n            stopped_at_s = now\n",
        "[0] + 1)\n            stopped_at_s = now\n",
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
    Mutation(
        "the Vesc stops the car when the port opens",
        "runtime/vesc.py", '        self.stop("start")\n', "        pass\n",
        (VESC + "test_drive_returns_what_was_sent_after_clamping",),
    ),
    Mutation(
        "a stop is tried before a lost port is let go",
        "runtime/vesc_link.py", "self.port.write(self.stop_bytes)  # try a stop before letting the port go", "pass",
        (VESC + "test_a_failing_write_tries_a_stop_before_the_port_is_let_go",),
    ),
    Mutation(
        "the watchdog repeats its stop while the loop stays silent",
        "runtime/watchdog.py", "                self.vesc.repeat_stop()\n", "                pass\n",
        (LOOP + "test_the_watchdog_says_its_stop_again_while_the_loop_stays_silent",),
    ),
    Mutation(
        "the guard repeats its stop while edge-run stays frozen",
        "runtime/guard.py", "a byte was lost\n            _send_stop(serial_fd, stop)\n", "a byte was lost\n            pass\n",
        (GUARD + "test_a_guard_whose_edge_run_stays_frozen_says_the_stop_again",),
    ),
    Mutation(
        "the guard throws away queued commands before its stop",
        "runtime/guard.py", "        termios.tcflush(fd, termios.TCOFLUSH)\n", "        pass\n",
        (GUARD + "test_the_guards_stop_overtakes_commands_still_queued_for_the_vesc",),
    ),
    Mutation(
        "the guard counts its stop",
        "runtime/guard.py", 'struct.pack_into("<I", shared, 0, struct.unpack_from("<I", shared, 0)[0] + 1)', "pass",
        (GUARD + "test_a_stale_heartbeat_while_driving_stops_the_car_and_is_counted",),
    ),
    Mutation(
        "edge-run looks at the guard before each driving command",
        "runtime/vesc.py", "            self.guard.heed()\n            moving = moving and", "            moving = moving and",
        (VESC + "test_after_the_guard_stopped_the_car_no_command_moves_it",),
    ),
    Mutation(
        "no driving command before a live guard heard that the car drives",
        "runtime/vesc.py", "not self._refused and self.guard.watches()", "not self._refused",
        (VESC + "test_no_driving_command_reaches_the_wire_before_a_live_guard_heard_that_the_car_drives",),
    ),
    Mutation(
        "a guard that is gone ends the run",
        "runtime/vesc_guard.py", 'raise SafetyFault(f"{error}; the car was stopped") from None', "pass",
        (VESC + "test_a_guard_that_is_gone_ends_the_run_at_the_next_heartbeat",),
    ),
    Mutation(
        "a guard that cannot start again ends the run",
        "runtime/vesc_guard.py", "        if self.failure:\n            raise SafetyFault", "        if False:\n            raise SafetyFault",
        (VESC + "test_a_guard_that_cannot_start_again_after_a_reconnect_refuses_motion_and_ends_the_run",),
    ),
    Mutation(
        "a guard that cannot start at open is refused",
        "runtime/vesc.py", "                if self.guard.failure:\n", "                if False:\n",
        (VESC + "test_a_guard_that_cannot_start_at_open_is_refused_with_one_line",),
    ),
    Mutation(
        "allow_motion refuses after a stop the caller has not seen",
        "runtime/vesc.py", "if self.stops != stops_seen or self.link.closed", "if self.link.closed",
        (VESC + "test_nothing_moves_before_motion_is_allowed_and_every_stop_latches",),
    ),
    Mutation(
        "a failed reader stops the car",
        "runtime/vesc.py", 'self.stop(f"the VESC reader failed', 'str(f"the VESC reader failed',
        (VESC + "test_a_reader_that_dies_stops_the_car_for_the_rest_of_the_run",),
    ),
    Mutation(
        "the port is taken with TIOCEXCL",
        "runtime/serial_port.py", "        fcntl.ioctl(port.fd, termios.TIOCEXCL)\n", "        pass\n",
        (VESC + "test_the_port_is_taken_with_tiocexcl_not_only_an_advisory_lock",),
    ),
    Mutation(
        "a stop warms the model up again",
        "runtime/arming.py", "                self._warm = 0\n", "                pass\n",
        (ARMING + "test_a_stop_starts_the_warm_up_again",),
    ),
    Mutation(
        "after a stop the dead-man must be pressed again",
        "runtime/arming.py", "                self._need_release = True\n", "                pass\n",
        (ARMING + "test_the_deadman_arms_only_when_pressed_after_the_start_and_after_every_stop",),
    ),
    Mutation(
        "a VESC fault disarms",
        "runtime/arming.py", "            if self.armed and not_ready:\n                self._disarm(not_ready)\n",
        "            if self.armed and not_ready:\n                pass\n",
        (ARMING + "test_a_fault_while_armed_disarms",),
    ),
    Mutation(
        "a car that arms itself is refused on a real port",
        "runtime/session.py", "    if not safety.require_arm and not practice:\n", "    if False:\n",
        (CLI + "test_a_car_that_arms_itself_is_refused_on_a_real_port",),
    ),
    Mutation(
        "a car without a guard is refused on a real port",
        "runtime/session.py", "    if not safety.guard and not practice:\n", "    if False:\n",
        (SESSION + "test_no_guard_is_refused_on_a_real_port",),
    ),
    Mutation(
        "a VESC whose own timeout is off or long is refused",
        "runtime/vesc.py", "    if problem and not beyond_caps:\n", "    if False:\n",
        (SESSION + "test_a_vesc_whose_own_timeout_is_never_or_long_is_refused_unless_a_reason_is_given",),
    ),
    Mutation(
        "the dashboard's STOP stops the car",
        "runtime/dashboard_server.py", 'reply = self.owner.control.stop("the dashboard")', "reply = self.owner.control.status()",
        (DASHBOARD + "test_stop_acts_on_its_request_line_before_headers_or_body_arrive",),
    ),
    Mutation(
        "the dashboard's ARM wants an allowed network",
        "runtime/dashboard.py", "        if not any(address in network for network in self.arm_from):\n", "        if False:\n",
        (DASHBOARD + "test_arm_needs_the_token_and_an_allowed_network_and_stop_needs_nothing",),
    ),
    Mutation(
        "the dashboard's ARM wants the token",
        "runtime/dashboard.py", "        if not hmac.compare_digest(token.encode(), self.token.encode()):\n", "        if False:\n",
        (DASHBOARD + "test_arm_needs_the_token_and_an_allowed_network_and_stop_needs_nothing",),
    ),
    Mutation(
        "the dashboard's ARM wants its own page",
        "runtime/dashboard.py", "        refused = _cross_origin(request.headers, self.port, self.scheme)\n        if refused:\n",
        '        refused = ""\n        if refused:\n',
        (DASHBOARD + "test_arm_from_another_origin_a_rebound_name_or_a_simple_form_post_is_refused",),
    ),
    Mutation(
        "a fixed ARM token is not sent over plain HTTP off this computer",
        "runtime/config.py", "        if not dashboard.tls and not _loopback(host):\n", "        if False:\n",
        (DASHBOARD + "test_a_fixed_token_needs_https_off_this_computer_and_is_a_password",),
    ),
    Mutation(
        "the unit's ExecStopPost writes the stop as root",
        "runtime/deploy/edge-run.service", "ExecStopPost=+/opt", "ExecStopPost=/opt",
        (CLI + "test_the_unit_stops_the_vesc_after_its_last_process_and_keeps_the_oom_killer_away",),
    ),
    Mutation(
        "the dashboard limits ARM guesses",
        "runtime/dashboard.py", "        if len(self._wrong_guesses) >= ARM_GUESSES:\n", "        if False:\n",
        (DASHBOARD + "test_arm_guesses_are_limited",),
    ),
    Mutation(
        "edge-run stop --vesc writes the stop",
        "runtime/cli.py", "            port.write(stop_bytes(config.steering, config.speed))\n", "            pass\n",
        (CLI + "test_stop_vesc_writes_the_stop_to_the_port_itself",),
    ),
    Mutation(
        "the caps hold",
        "runtime/config.py", '        check_range(key, value, low, cap, _caps(name))\n', "        pass\n",
        (CONFIG + "test_limits_past_the_caps_need_that_cap_named_with_a_reason",),
    ),
    Mutation(
        "a model's steering limits must limit",
        "edge/metadata.py", "        or not -MAX_STEERING_LIMIT_RAD <= value[0] < 0 < value[1] <= MAX_STEERING_LIMIT_RAD\n",
        "        or False\n",
        (METADATA + "test_a_model_file_with_steering_limits_that_do_not_limit_is_refused",),
    ),
    # The third round (a dirty line, a dropped operator link, a flood, a full disk).
    Mutation(
        "the VESC decoder skips a start byte whose length no packet has",
        "runtime/vesc_protocol.py", "            used = start + 1  # no VESC packet is that long: not a start byte\n",
        "            break\n",
        ("tests/test_runtime_vesc_protocol.py::test_one_flipped_bit_costs_the_one_reply_it_hit_and_never_blinds_the_reader",),
    ),
    Mutation(
        "stale VESC values stop the car",
        "runtime/vesc_reader.py", "        if self.stale_ms and age_ms is not None and age_ms > self.stale_ms:\n",
        "        if False:\n",
        (LOOP + "test_a_vesc_that_stops_answering_stops_the_car_once_its_values_are_stale",),
    ),
    Mutation(
        "a reconnected VESC is asked its timeout again",
        "runtime/vesc.py", "        self.reports.forget_firmware()\n        port.write(ASK_WHO)\n", "        pass\n",
        (LOOP + "test_a_vesc_that_comes_back_with_an_unsafe_timeout_is_never_driven",),
    ),
    Mutation(
        "an unsafe VESC timeout is a fault",
        "runtime/vesc_reader.py", "        if self.safe_timeout and (problem := timeout_problem(self.firmware, self.app_timeout)):\n",
        "        if False:\n",
        (LOOP + "test_a_vesc_that_comes_back_with_an_unsafe_timeout_is_never_driven",),
    ),
    Mutation(
        "edge-calibrate checks the VESC's timeout before the motor turns",
        "runtime/calibrate.py", "            check_vesc_timeout(vesc, terminal.say, terminal.say, lifted)\n", "            pass\n",
        ("tests/test_runtime_calibrate.py::test_a_vesc_that_would_keep_its_last_command_is_never_driven_by_calibration",),
    ),
    Mutation(
        "a lapsed ARM lease disarms",
        "runtime/arming.py", "                if silent_ms > self.lease_ms:\n", "                if False:\n",
        (ARMING + "test_an_arm_lasts_only_while_its_lease_is_renewed",
         CLI + "test_an_edge_run_arm_that_falls_silent_disarms_the_car_within_its_lease"),
    ),
    Mutation(
        "an ARM's connection that closes disarms",
        "runtime/control.py", "            if lease and reason:\n", "            if False:\n",
        (CONTROL + "test_an_arm_lasts_while_its_connection_renews_it_and_ends_with_it",),
    ),
    Mutation(
        "the control channel answers STOP without a thread",
        "runtime/control.py", '            reply = self.control.stop("the control channel")\n',
        '            threading.Thread(target=self.control.stop, args=("the control channel",)).start()\n'
        "            reply = self.control.status()\n",
        (CONTROL + "test_stop_is_acted_on_when_no_thread_can_be_started",),
    ),
    Mutation(
        "the control channel outlives a failing accept",
        "runtime/control.py", "                time.sleep(ACCEPT_RETRY_S)\n                continue\n", "                return\n",
        (CONTROL + "test_the_channel_outlives_failing_accepts",),
    ),
    Mutation(
        "ARM from the control channel is for edge-run's user",
        "runtime/control.py", "        if uid in (0, os.getuid()):\n", "        if True:\n",
        (CONTROL + "test_arm_is_refused_to_another_user_who_may_still_stop",),
    ),
    Mutation(
        "a flood from other addresses never closes a waiting STOP",
        "runtime/dashboard_server.py", "                self._drop_oldest_of(flooder)\n",
        "                self._drop(min(self.connections.values(), key=lambda c: c.opened_s))\n",
        (DASHBOARD + "test_a_stop_client_that_connected_before_a_flood_is_answered_and_stops_the_car",),
    ),
    Mutation(
        "ARM over plain HTTP only from this computer",
        "runtime/dashboard.py", "        if self.tls is None and not address.is_loopback:\n", "        if False:\n",
        (DASHBOARD + "test_arm_over_plain_http_comes_only_from_this_computer",),
    ),
    Mutation(
        "a dead guard lets no command through",
        "runtime/vesc_guard.py",
        "        return guard is not None and guard.responsive and guard.wait_heard_driving(GUARD_ACK_S)\n",
        "        return guard is not None and guard.wait_heard_driving(GUARD_ACK_S)\n",
        (VESC + "test_what_a_dead_guard_last_heard_lets_no_command_through",),
    ),
    Mutation(
        "a stopped guard ends the run",
        "runtime/vesc_guard.py", "        if not guard.responsive:\n", "        if False:\n",
        (VESC + "test_a_stopped_guard_is_noticed_and_ends_the_run",),
    ),
    Mutation(
        "a failed recording or telemetry write ends the drive",
        "runtime/loop.py", '        if failure := self.telemetry.failure or getattr(self.recorder, "failure", ""):', "        if False:",
        (LOOP + "test_a_full_disk_ends_the_drive_with_why_and_the_exit_never_hangs",),
    ),
    Mutation(
        "a practice-only setting needs a virtual VESC of this process tree",
        "runtime/session.py", "practice = port is None or is_virtual_vesc(port)  # no VESC, or a virtual one\n",
        'practice = port is None or os.path.realpath(port).startswith("/dev/pts/")\n',
        (SESSION + "test_a_real_vesc_bridged_onto_a_pseudo_terminal_is_no_practice",),
    ),
    Mutation(
        "edge-run stop --vesc stops whatever the config became",
        "runtime/cli.py", "    config, problems = stop_settings(args.config, args.port)\n",
        '    config, problems = load_config(args.config, {"vesc.port": args.port}), []\n',
        (CLI + "test_the_final_stop_goes_out_whatever_the_config_became",),
    ),
    Mutation(
        "the car's servo range binds the model's steering",
        "runtime/session.py", "    binding = (max(car[0], wanted[0]), min(car[1], wanted[1]))\n", "    binding = wanted\n",
        (SESSION + "test_the_cars_servo_range_binds_a_model_that_asks_for_more_and_it_is_said",),
    ),
    Mutation(
        "a frame too old to act on is not acted on",
        "runtime/loop.py", "            if not age_ms > camera.max_frame_age_ms or not self.source.info.realtime:\n",
        "            if True:\n",
        (LOOP + "test_frames_too_old_to_act_on_are_not_and_only_such_frames_stop_the_car_as_a_stall",),
    ),
)  # fmt: skip


def run(mutation: Mutation, tree: Path) -> tuple[str, float]:
    """(what caught it, seconds) in the copy `tree`: "" when nothing did."""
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
        caught = ""
        for label, tests in (("the named test", mutation.tests), ("the safety set", SAFETY_TESTS)):
            outcome = _pytest(tree, tests)
            if outcome == "timed out" and mutation.hangs:
                caught = f"{label} (a hang: {mutation.hangs})"
            elif outcome == "failed":
                caught = label
            if caught or outcome == "timed out":
                break
    finally:
        path.write_text(original)  # whatever happened, the source is put back
    return caught, time.monotonic() - started


def _pytest(tree: Path, tests: tuple[str, ...]) -> str:
    """ "failed", "passed" or "timed out": the tests, run in `tree`, stopping at the first failure."""
    try:
        result = subprocess.run(
            [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests],
            cwd=tree, capture_output=True, text=True, timeout=TIMEOUT_S,
        )  # fmt: skip
    except subprocess.TimeoutExpired:
        return "timed out"
    if result.returncode == 4:  # a test id that does not exist: the script is out of date
        raise SystemExit(f"{' '.join(tests)}: no such test; update this script\n{result.stdout[-500:]}")
    return "failed" if result.returncode != 0 else "passed"


def copy_of_the_sources(into: Path) -> Path:
    """The packages, tests and settings, where the mutations can do no harm (run from there,
    Python imports them before the installed, editable ones)."""
    for name in ("edge", "runtime", "export", "benchmarks", "tests", "scripts", "tools", "pyproject.toml"):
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
    print("| stop path or refusal disabled | caught by | s |\n|---|---|---:|", flush=True)
    with tempfile.TemporaryDirectory(prefix="mutate-stops-") as directory:
        tree = copy_of_the_sources(Path(directory))
        for mutation in chosen:
            caught, seconds = run(mutation, tree)
            print(f"| {mutation.name} | {caught or '**nothing**'} | {seconds:.0f} |", flush=True)
            if not caught:
                survivors.append(mutation.name)
    print(
        f"\n{len(chosen) - len(survivors)} of {len(chosen)} stop paths and refusals are proven by a failing test"
    )
    return 1 if survivors else 0


if __name__ == "__main__":
    raise SystemExit(main())
