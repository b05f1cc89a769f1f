"""A person on a gamepad (python-evdev events): the dead-man and the override while the model
drives, the human driver, and a gamepad whose state cannot be trusted (silent, dropped events,
unplugged) read as no person at all."""

from __future__ import annotations

import json
import threading
import time

import pytest
from evdev import AbsInfo, InputEvent, ecodes

from edge.preprocess import FrameSpec
from runtime.arming import Arming
from runtime.config import SteeringSettings, TeleopSettings, load_config
from runtime.errors import GamepadError
from runtime.gamepad import Gamepad, HumanDriver
from runtime.loop import DriveLoop, LoopOptions
from runtime.telemetry import Telemetry
from runtime.vesc import Vesc
from tests.support import FakeSource, ScriptedPolicy

SPEC = FrameSpec(raw_width=424, raw_height=240, downscale=2)
CAR_RANGE = SteeringSettings().limits_rad  # the F1TENTH mapping: −0.263 … +0.313 rad
FRAME_S = 1 / 30


class FakePad:
    """What evdev.InputDevice offers: absinfo(), active_keys(), a non-blocking read(). `press`,
    `move` and `report` deliver events (each followed by a SYN report); `lose` changes the
    state without delivering it (then a SYN_DROPPED); `unplug` makes read() fail."""

    def __init__(self):
        self.keys: set[int] = set()
        self.axes = {ecodes.ABS_X: 128, ecodes.ABS_RZ: 0}
        self.pending: list[InputEvent] = []
        self.unplugged = False
        self._lock = threading.Lock()

    def absinfo(self, code):
        return AbsInfo(value=self.axes.get(code, 0), min=0, max=255, fuzz=0, flat=0, resolution=0)

    def active_keys(self):
        return sorted(self.keys)

    def _deliver(self, *events, state=True):
        with self._lock:
            for kind, code, value in events:
                if state and kind == ecodes.EV_KEY:
                    (self.keys.add if value else self.keys.discard)(code)
                elif state and kind == ecodes.EV_ABS:
                    self.axes[code] = value
                self.pending.append(InputEvent(0, 0, kind, code, value))
            self.pending.append(InputEvent(0, 0, ecodes.EV_SYN, ecodes.SYN_REPORT, 0))

    def press(self, code, held=True):
        self._deliver((ecodes.EV_KEY, code, 1 if held else 0))

    def move(self, code, value):
        self._deliver((ecodes.EV_ABS, code, value))

    def report(self):
        """A report with no change (a pad that reports continuously)."""
        self._deliver()

    def lose(self, code, held):
        with self._lock:
            (self.keys.add if held else self.keys.discard)(code)
            self.pending.append(InputEvent(0, 0, ecodes.EV_SYN, ecodes.SYN_DROPPED, 0))
            self.pending.append(InputEvent(0, 0, ecodes.EV_KEY, code, int(held)))  # part of a lost report
            self.pending.append(InputEvent(0, 0, ecodes.EV_SYN, ecodes.SYN_REPORT, 0))

    def read(self):
        with self._lock:
            if self.unplugged:
                raise OSError(19, "No such device")
            if not self.pending:
                raise BlockingIOError
            events, self.pending = self.pending, []
        return iter(events)

    def close(self):
        pass


def test_stick_trigger_and_deadman_map_to_steering_and_throttle():
    pad = FakePad()
    with Gamepad(TeleopSettings(device="fake"), CAR_RANGE, device=pad) as gamepad:
        assert gamepad.poll().steering_rad == pytest.approx(0.0, abs=0.002) and gamepad.state.throttle == 0.0
        pad.move(ecodes.ABS_X, 255)  # stick full right
        pad.move(ecodes.ABS_RZ, 128)  # trigger half way, dead-man not held
        state = gamepad.poll()
        assert state.steering_rad == pytest.approx(CAR_RANGE[0]) and state.throttle == 0.0 and state.override
        pad.move(ecodes.ABS_X, 0)  # full left: the car's whole range that way (it is not symmetric)
        assert gamepad.poll().steering_rad == pytest.approx(CAR_RANGE[1])
        pad.move(ecodes.ABS_X, 255)
        pad.press(ecodes.BTN_TR)
        state = gamepad.poll()
        assert state.deadman and state.throttle == pytest.approx(128 / 255)
        pad.press(ecodes.BTN_TR, held=False)  # let go: no throttle
        assert gamepad.poll().throttle == 0.0


def test_unknown_axis_name_is_refused():
    with pytest.raises(GamepadError, match="unknown input code 'ABS_NOPE'"):
        Gamepad(TeleopSettings(device="fake", steering_axis="ABS_NOPE"), CAR_RANGE, device=FakePad())


def test_silence_dropped_events_and_an_unplug_read_as_no_person():
    pad = FakePad()
    clock = [0.0]
    settings = TeleopSettings(device="fake", stale_ms=150)
    with Gamepad(settings, CAR_RANGE, device=pad, clock=lambda: clock[0]) as gamepad:
        pad.press(ecodes.BTN_TR)
        assert gamepad.poll().deadman
        clock[0] = 0.2  # nothing for 200 ms, not even a SYN report
        state = gamepad.poll()
        assert not state.deadman and state.problem == "the gamepad has been silent for 200 ms"
        pad.report()
        assert gamepad.poll().deadman  # it speaks again: its state is read back
        pad.lose(ecodes.BTN_TR, held=False)  # released, but the events were dropped
        state = gamepad.poll()
        assert state.problem == "gamepad events were dropped (SYN_DROPPED)" and not state.deadman
        assert not gamepad._deadman  # resynchronized from the device: the button is up
        pad.unplugged = True
        assert gamepad.poll().problem.startswith("the gamepad is gone")


def make_loop(wire, policy, **overrides):
    settings = {"output.summary_s": 0.0, "safety.arm_frames": 2, "speed.duty": 0.1, "teleop.device": "fake"}
    config = load_config(None, {**settings, **overrides})
    pad = FakePad()
    gamepad = Gamepad(config.teleop, config.steering.limits_rad, device=pad)
    vesc = Vesc(wire.port, config.steering, config.speed)
    loop = DriveLoop(
        FakeSource(SPEC),
        policy,
        vesc,
        config,
        Arming.of(config.safety, deadman=True),
        Telemetry(),
        options=LoopOptions(gamepad=gamepad),
    )
    return loop, pad


class KeepReporting:
    """A pad that reports continuously (as analog sticks do), from a thread."""

    def __init__(self, pad: FakePad):
        self.pad, self.running = pad, True
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self):
        while self.running:
            self.pad.report()
            time.sleep(0.02)


def drive_with(loop, pad, actions):
    """Runs the loop in a thread with a pad that keeps reporting; `actions(pad, reporter)`."""
    reporter = KeepReporting(pad)
    with loop.gamepad, loop.vesc:
        thread = threading.Thread(target=loop.run)
        thread.start()
        try:
            actions(pad, reporter)
        finally:
            loop.stop.set("test")
            thread.join(5)
            reporter.running = False


def test_the_model_drives_only_while_the_deadman_is_held_and_stops_within_a_frame(wire):
    loop, pad = make_loop(wire, ScriptedPolicy([0.1]))

    def actions(pad, reporter):
        time.sleep(0.3)
        assert not wire.moving()  # the model runs, nobody holds the button
        pad.press(ecodes.BTN_TR)
        assert wire.wait_for(lambda w: w.moving(), 2.0)
        time.sleep(0.2)
        released_at = time.monotonic()
        pad.press(ecodes.BTN_TR, held=False)
        assert wire.stop_delay(released_at) <= 2 * FRAME_S
        time.sleep(0.2)
        assert all(duty == 0 for duty in wire.duty_after_stop(released_at))

    drive_with(loop, pad, actions)


@pytest.mark.parametrize("trouble", ["silent", "dropped", "unplugged"])
def test_untrustworthy_gamepad_stops_the_car_until_the_deadman_is_pressed_again(wire, trouble):
    loop, pad = make_loop(wire, ScriptedPolicy([0.1]))

    def actions(pad, reporter):
        time.sleep(0.2)
        pad.press(ecodes.BTN_TR)
        assert wire.wait_for(lambda w: w.moving(), 2.0)
        event_at = time.monotonic()
        if trouble == "silent":
            reporter.running = False
        elif trouble == "dropped":
            pad.lose(ecodes.BTN_TL, held=False)  # events lost; the dead-man is still held
        else:
            pad.unplugged = True
        within_s = (0.150 if trouble == "silent" else 0.0) + 2 * FRAME_S + 0.03
        assert wire.stop_delay(event_at) <= within_s
        time.sleep(2 * FRAME_S)
        assert {"silent": "silent", "dropped": "dropped", "unplugged": "gone"}[trouble] in loop.arming.reason
        if trouble == "silent":
            reporter = KeepReporting(pad)  # it speaks again, the button still held
        pad.unplugged = False
        time.sleep(0.5 if trouble != "unplugged" else 1.3)  # (a vanished pad is reopened once a second)
        assert all(duty == 0 for duty in wire.duty_after_stop(event_at))  # held through it: not enough
        pad.press(ecodes.BTN_TR, held=False)
        time.sleep(0.1)
        pressed_at = time.monotonic()
        pad.press(ecodes.BTN_TR)
        assert wire.wait_for(lambda w: any(duty > 0 for duty in w.duty_after(pressed_at)), 2.0)
        reporter.running = False

    drive_with(loop, pad, actions)


def test_the_stick_takes_steering_and_throttle_over_from_the_model(wire):
    loop, pad = make_loop(wire, ScriptedPolicy([0.05]))

    def actions(pad, reporter):
        time.sleep(0.2)  # the loop sees the button up first: a press held from the start does not arm
        pad.move(ecodes.ABS_RZ, 255)  # full trigger
        pad.press(ecodes.BTN_TR)
        assert wire.wait_for(lambda w: w.moving(), 2.0)
        pad.move(ecodes.ABS_X, 0)  # stick full left: the car's +0.313 rad, its servo's 0.15
        assert wire.wait_for(lambda w: any(abs(s - 0.15) < 1e-3 for _, s in w.of("servo")), 2.0)

    drive_with(loop, pad, actions)
    model_servo = 0.5304 - 1.2135 * 0.05
    servo = [s for _, s in wire.of("servo")]
    assert any(abs(s - model_servo) < 1e-3 for s in servo) and min(servo) == pytest.approx(0.15)


def test_the_human_driver_drives_the_loop_with_the_trigger_as_speed(wire):
    config = load_config(None, {"output.summary_s": 0.0, "safety.arm_frames": 2, "speed.duty": 0.2})
    pad = FakePad()
    pad.press(ecodes.BTN_TR)  # held since before the start: it must be released and pressed
    gamepad = Gamepad(config.teleop, config.steering.limits_rad, device=pad)
    vesc = Vesc(wire.port, config.steering, config.speed)
    loop = DriveLoop(
        FakeSource(SPEC),
        HumanDriver(gamepad),
        vesc,
        config,
        Arming.of(config.safety, deadman=True),
        Telemetry(),
        options=LoopOptions(gamepad=gamepad),
    )

    def actions(pad, reporter):
        time.sleep(0.2)
        assert not wire.moving()
        pad.press(ecodes.BTN_TR, held=False)
        pad.press(ecodes.BTN_TR)
        pad.move(ecodes.ABS_RZ, 255)
        pad.move(ecodes.ABS_X, 0)  # full left
        assert wire.wait_for(lambda w: any(abs(d - 0.2) < 1e-6 for _, d in w.of("duty")), 2.0)

    drive_with(loop, pad, actions)
    assert wire.wait_for(lambda w: w.ends_stopped(), 2.0)
    # Full left: the car's +0.313 rad, servo −1.2135 · 0.313 + 0.5304 = 0.15, its servo_min.
    assert min(s for _, s in wire.of("servo")) == pytest.approx(0.15)


def test_a_takeover_and_a_dropped_take_reach_the_dataset_as_who_drove_and_what_it_weighs(wire, tmp_path):
    """The model drives with a person's hand on the pad: the person takes over with the stick,
    gives it back, presses drop (a bad take); every frame says who drove and what the model
    asked, the episode where the takeover was and what was dropped, and the dataset built from
    it weighs the person's frames and leaves the model's own commands and the dropped take out."""
    import numpy as np

    from edge.data.build import build_dataset
    from edge.data.formats.episode import episode_recording
    from edge.episodes import DRIVER_MODEL, DRIVER_PERSON, iter_chunks, read_episode_meta
    from runtime.record import EpisodeRecorder

    loop, pad = make_loop(wire, ScriptedPolicy([0.05]), **{"output.drop_last_s": 0.3})
    recorder = EpisodeRecorder(tmp_path / "episodes", loop.source.info, driver="model")
    loop.recorder = recorder

    def actions(pad, reporter):
        time.sleep(0.2)
        pad.press(ecodes.BTN_TR)
        assert wire.wait_for(lambda w: w.moving(), 2.0)
        time.sleep(0.4)
        pad.move(ecodes.ABS_X, 40)  # the person steers: a takeover
        time.sleep(0.5)
        pad.move(ecodes.ABS_X, 128)  # and gives the wheel back
        time.sleep(0.8)
        pad.press(ecodes.BTN_WEST)  # the last 0.3 s were a bad take
        pad.press(ecodes.BTN_WEST, held=False)
        time.sleep(0.3)

    with recorder:
        drive_with(loop, pad, actions)
    meta = read_episode_meta(recorder.directory)
    chunks = list(iter_chunks(recorder.directory))
    driver = np.concatenate([c["driver"] for c in chunks])
    asked = np.concatenate([c["model_steering_rad"] for c in chunks])
    stamps = np.concatenate([c["timestamp_ms"] for c in chunks])
    assert set(driver) == {DRIVER_MODEL, DRIVER_PERSON} and np.allclose(asked, 0.05)
    ((start, end),) = meta["takeovers_ms"]
    person = stamps[driver == DRIVER_PERSON]
    assert (start, end) == (person.min(), person.max()) and 300 < end - start < 700
    ((dropped_from, dropped_to),) = meta["dropped_ms"]
    assert 250 <= dropped_to - dropped_from <= 350 and dropped_to > end
    assert meta["integrity"]["ok"] and meta["integrity"]["frames"] == len(driver)

    report = build_dataset([episode_recording(recorder.directory)], tmp_path / "dataset", downscale=2,
                           correction_weight=3.0)  # fmt: skip
    shards = [np.load(path) for path in sorted((tmp_path / "dataset").glob("shard-*.npz"))]
    kept = np.concatenate([shard["timestamp_ms"] for shard in shards])
    weight = np.concatenate([shard["weight"] for shard in shards])
    assert not np.any((kept >= dropped_from) & (kept <= dropped_to))  # the bad take is out
    assert report.frames == len(kept) < len(driver)
    assert set(weight[np.isin(kept, person)]) == {3.0} and set(weight[~np.isin(kept, person)]) == {0.0}
    manifest = json.loads((tmp_path / "dataset" / "manifest.json").read_text())
    assert manifest["weighted"] and manifest["recordings"][0]["takeovers"] == 1


def test_a_recording_that_failed_its_own_check_or_a_corrupt_chunk_is_refused_with_why(tmp_path):
    import numpy as np

    from edge.data.formats.episode import episode_recording
    from edge.data.recording import SourceDataError
    from runtime.frames import Frameset
    from runtime.record import EpisodeRecorder

    source = FakeSource(SPEC)
    with EpisodeRecorder(tmp_path / "a", source.info, driver="model") as recorder:  # live, 30 fps
        for number in range(1, 40):
            rgb, depth = source._frames[0]
            recorder.write(Frameset.of(rgb, depth, number * 3, number * 100.0), 0.0, None)  # 10 fps, gaps
    assert not recorder.meta["integrity"]["ok"]
    assert "FAILED its check: only 10.0 of the camera's 30 fps" in recorder.integrity_line()
    with pytest.raises(SourceDataError, match="failed its own check when it was recorded .only 10.0"):
        episode_recording(recorder.directory)
    with EpisodeRecorder(tmp_path / "b", source.info, driver="model") as good:
        for number in range(1, 40):
            rgb, depth = source._frames[0]
            good.write(Frameset.of(rgb, depth, number, number * 1000 / 30), 0.0, None)
    assert good.meta["integrity"]["ok"], good.meta["integrity"]
    chunk = good.directory / "chunk-00000.npz"
    arrays = dict(np.load(chunk))
    arrays["steering_rad"] = arrays["steering_rad"][:-3]  # a steering log out of step with the frames
    np.savez(chunk, **arrays)
    with pytest.raises(
        SourceDataError, match="chunk-00000.npz: corrupt: 29 values of steering_rad for 32 frames"
    ):
        list(episode_recording(good.directory).chunks())
