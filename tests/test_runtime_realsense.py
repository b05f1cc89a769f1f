"""The camera path through real librealsense: a software_device and recorded files."""

from __future__ import annotations

import gc
import time

import numpy as np
import pytest

from benchmarks.mock_devices import SoftwareCamera, record
from edge.preprocess import FrameSpec
from runtime.errors import SourceEnded, SourceError, SourceStalled
from runtime.realsense import RealSenseSource, RecordingSource

SPEC = FrameSpec(raw_width=424, raw_height=240, downscale=2)


def test_a_stopped_camera_feed_has_ended():
    """Stopping the mocked camera's feed waits for its thread: one still inside librealsense
    when Python exits aborts the process (edge-bench ended with status 134 now and then)."""
    import threading

    camera = SoftwareCamera(SPEC, fps=10)
    feed = camera.stream()
    time.sleep(0.05)
    feed.set()
    assert camera.sent >= 1
    assert "software-camera" not in [thread.name for thread in threading.enumerate()]


def test_live_source_delivers_synthetic_framesets_through_librealsense():
    camera = SoftwareCamera(SPEC)
    source = RealSenseSource(424, 240, 30, align_depth_to_color=False, device=camera.device)
    with source:
        halt = camera.stream()
        try:
            framesets = [source.read(timeout_s=1.0) for _ in range(10)]
        finally:
            halt.set()
    assert source.info.depth_units_m == pytest.approx(0.001)
    assert source.info.intrinsics.width == 424
    numbers = [f.frame_number for f in framesets]
    assert numbers == sorted(numbers) and len(set(numbers)) == 10
    for frameset in framesets:
        rgb, depth = camera.frames[(frameset.frame_number - 1) % len(camera.frames)]
        assert np.array_equal(frameset.rgb, rgb) and np.array_equal(frameset.depth, depth)
        assert not frameset.rgb.flags.writeable


def test_aligned_depth_is_reprojected_into_the_color_camera():
    """The car's default for RGB-D models: depth aligned to color by librealsense, on the
    loop thread. With the color camera 15 mm beside the depth origin, a plane at 1 m shifts by
    fx · 0.015 / 1 ≈ 4.6 px, so aligned depth is the unaligned frame moved sideways."""
    camera = SoftwareCamera(SPEC)
    camera.frames = [(rgb, np.full_like(depth, 1000)) for rgb, depth in camera.frames]  # 1 m
    with RealSenseSource(424, 240, 30, align_depth_to_color=True, device=camera.device) as source:
        halt = camera.stream()
        try:
            frameset = source.read(timeout_s=1.0)
        finally:
            halt.set()
    assert source.info.depth_aligned_to_color and frameset.depth.shape == (240, 424)
    empty = np.flatnonzero((frameset.depth == 0).all(axis=0))
    assert empty.tolist() == [0, 1, 2, 3]  # the strip no depth pixel lands in: 4.6 px wide
    assert (frameset.depth[:, 4:] == 1000).mean() > 0.97  # the rest, bar librealsense's rounding gaps


def test_live_source_keeps_only_the_newest_and_reports_a_stall():
    camera = SoftwareCamera(SPEC)
    with RealSenseSource(424, 240, 30, align_depth_to_color=False, device=camera.device) as source:
        for index in range(5):  # five framesets arrive before the loop asks for one
            camera.send(index)
        newest = source.read(timeout_s=1.0)
        assert newest.frame_number == 5  # the stale four were dropped, not queued
        with pytest.raises(SourceStalled, match="within 100 ms"):
            source.read(timeout_s=0.1)


def test_unsupported_resolution_is_refused_with_the_reason():
    camera = SoftwareCamera(SPEC)
    with pytest.raises(SourceError, match="no RGB8 or Z16 stream at 848x480 30 fps"):
        RealSenseSource(848, 480, 30, device=camera.device).__enter__()


def test_recording_replays_every_frame(tmp_path):
    path = tmp_path / "drive.db3"
    sent = record(path, SPEC, 20)
    gc.collect()
    with RecordingSource(path, align_depth_to_color=False) as source:
        assert not source.info.realtime and (source.info.width, source.info.height) == (424, 240)
        framesets = []
        with pytest.raises(SourceEnded):
            while True:
                framesets.append(source.read(timeout_s=0.1))
    numbers = [f.frame_number for f in framesets]
    # librealsense's player starts in real time before set_real_time(False) takes hold and so
    # often loses the first framesets (frame 1 in ~1 of 2 plays here, 1-2 in ~1 of 5, 1-3 seen
    # once in 30): every frame after it must come through, once, in order, unchanged, to the end.
    assert numbers[0] <= 4 and numbers == list(range(numbers[0], 21))
    for frameset in framesets:
        rgb, depth = sent[frameset.frame_number - 1]
        assert np.array_equal(frameset.rgb, rgb) and np.array_equal(frameset.depth, depth)


def test_recording_paths_are_checked(tmp_path):
    with pytest.raises(SourceError, match="ends in .bag or .db3"):
        RecordingSource(tmp_path / "drive.mp4")
    with pytest.raises(SourceError, match="no such recording"):
        RecordingSource(tmp_path / "missing.bag")


def test_live_source_reopens_after_a_stall_and_streams_again():
    camera = SoftwareCamera(SPEC)
    with RealSenseSource(424, 240, 30, align_depth_to_color=False, device=camera.device) as source:
        halt = camera.stream(count=10)
        first = source.read(timeout_s=1.0).frame_number
        time.sleep(0.5)  # the camera stops sending
        with pytest.raises(SourceStalled):
            while True:
                source.read(timeout_s=0.1)
        assert source.reopen()  # sensors closed and opened again, as after a USB reset
        halt = camera.stream(count=10)
        try:
            again = source.read(timeout_s=1.0)
        finally:
            halt.set()
        assert first >= 1 and again.frame_number >= 1


class FailingSyncer:
    """What librealsense does while a camera is being unplugged: its calls raise."""

    def try_wait_for_frames(self, timeout_ms):
        raise RuntimeError("Frame didn't arrive within 5000 / device disconnected")


def test_a_librealsense_error_is_a_stall():
    camera = SoftwareCamera(SPEC)
    with RealSenseSource(424, 240, 30, align_depth_to_color=False, device=camera.device) as source:
        source._syncer = FailingSyncer()
        with pytest.raises(SourceStalled, match="camera error: .*device disconnected"):
            source.read(timeout_s=0.1)


def test_a_camera_that_fails_while_driving_stops_the_car_until_a_person_arms_again(wire):
    import threading

    from runtime.arming import Arming
    from runtime.config import load_config
    from runtime.loop import DriveLoop
    from runtime.telemetry import Telemetry
    from runtime.vesc import Vesc
    from tests.support import ScriptedPolicy, assert_stopped_for_good

    camera = SoftwareCamera(SPEC)
    config = load_config(None, {"output.summary_s": 0.0, "speed.duty": 0.1})
    source = RealSenseSource(424, 240, 30, align_depth_to_color=False, device=camera.device)
    with source, Vesc(wire.port, config.steering, config.speed) as vesc:
        halt = camera.stream()
        loop = DriveLoop(source, ScriptedPolicy([0.1]), vesc, config, Arming.of(config.safety), Telemetry())
        thread = threading.Thread(target=loop.run)
        thread.start()
        try:
            while not loop.arming.armed:
                loop.arming.request("the test", timeout_s=0.2)
            assert wire.wait_for(lambda w: w.moving(), 3.0)
            failed_at = time.monotonic()
            real_syncer, source._syncer = source._syncer, FailingSyncer()
            assert_stopped_for_good(wire, failed_at)
            source._syncer = real_syncer  # the camera is back: frames flow, nobody armed
            time.sleep(0.5)
            assert_stopped_for_good(wire, failed_at)
            assert loop.arming.reason.startswith("camera stalled (camera error:")
        finally:
            loop.stop.set("test")
            thread.join(5)
            halt.set()
