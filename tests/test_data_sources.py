"""Recordings other than episodes: ROS 1/ROS 2 bags (written here with rosbags), RealSense
recordings with a steering log; labels interpolated at frame timestamps; lap intervals."""

from __future__ import annotations

import json

import numpy as np
import pytest

from edge.data.build import build_dataset
from edge.data.formats.ros import ros_recording
from edge.data.recording import SourceDataError, label_frames
from runtime.config import SteeringSettings

WIDTH, HEIGHT = 96, 64
COLOR, DEPTH, DRIVE, SERVO, INFO = (
    "/camera/color/image_raw",
    "/camera/aligned_depth_to_color/image_raw",
    "/drive",
    "/commands/servo/position",
    "/camera/color/camera_info",
)
FRAME_MS = 1000 / 30
T0_S = 1_700_000_000  # bag stamps are wall-clock times


def steering_at(t_ms):
    """The steering command stream of the test drive: a slow sine (rad)."""
    return 0.3 * np.sin(2 * np.pi * np.asarray(t_ms) / 2000.0)


def frame_pixels(index):
    rgb = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
    rgb[..., 0] = index % 256
    rgb[..., 1] = np.arange(WIDTH, dtype=np.uint8)[None, :]
    depth = np.full((HEIGHT, WIDTH), 1000 + 10 * index, np.uint16)
    return rgb, depth


def write_bag(path, version, frames=60, steering="ackermann", depth_offset_ms=3.0, bgr=False):
    """Color at 30 fps, depth at 30 fps a few ms later, steering at 50 Hz (other times)."""
    from rosbags.typesys import Stores, get_typestore

    from edge.data.formats.ros import ros_typestore

    if version == 1:
        from rosbags.rosbag1 import Writer

        typestore = get_typestore(Stores.ROS1_NOETIC)
        typestore.register(
            {k: v for k, v in ros_typestore().fielddefs.items() if k.startswith("ackermann_msgs")}
        )
        writer, serialize = Writer(path), typestore.serialize_ros1
    else:
        from rosbags.rosbag2 import Writer

        typestore = ros_typestore()
        writer, serialize = Writer(path, version=9), typestore.serialize_cdr
    types = typestore.types
    header_fields = types["std_msgs/msg/Header"].__dataclass_fields__

    def header(t_ms):
        stamp = types["builtin_interfaces/msg/Time"](
            sec=int(t_ms // 1000), nanosec=int(round(t_ms % 1000 * 1e6))
        )
        return types["std_msgs/msg/Header"](
            **({"seq": 0} if "seq" in header_fields else {}), stamp=stamp, frame_id="camera"
        )

    def image(t_ms, array, encoding, bytes_per_pixel):
        return types["sensor_msgs/msg/Image"](
            header=header(t_ms),
            height=HEIGHT,
            width=WIDTH,
            encoding=encoding,
            is_bigendian=0,
            step=WIDTH * bytes_per_pixel,
            data=np.frombuffer(array.tobytes(), np.uint8),
        )

    messages = []
    for index in range(frames):
        t_ms = T0_S * 1000 + index * FRAME_MS
        rgb, depth = frame_pixels(index)
        color = rgb[..., ::-1] if bgr else rgb
        messages.append(
            (t_ms, COLOR, "sensor_msgs/msg/Image", image(t_ms, color, "bgr8" if bgr else "rgb8", 3))
        )
        messages.append(
            (
                t_ms + depth_offset_ms,
                DEPTH,
                "sensor_msgs/msg/Image",
                image(t_ms + depth_offset_ms, depth, "16UC1", 2),
            )
        )
    for t_ms in np.arange(T0_S * 1000 - 100, T0_S * 1000 + frames * FRAME_MS - 300, 20.0):
        angle = float(steering_at(t_ms - T0_S * 1000))
        if steering == "ackermann":
            drive = types["ackermann_msgs/msg/AckermannDrive"](
                steering_angle=angle, steering_angle_velocity=0.0, speed=1.0, acceleration=0.0, jerk=0.0
            )
            message = types["ackermann_msgs/msg/AckermannDriveStamped"](header=header(t_ms), drive=drive)
            messages.append((t_ms, DRIVE, "ackermann_msgs/msg/AckermannDriveStamped", message))
        else:
            servo = SteeringSettings().servo_for(angle)
            messages.append((t_ms, SERVO, "std_msgs/msg/Float64", types["std_msgs/msg/Float64"](data=servo)))
    k = [60.0, 0, 47.5, 0, 61.0, 31.5, 0, 0, 1]
    info_kwargs = dict(
        header=header(T0_S * 1000),
        height=HEIGHT,
        width=WIDTH,
        distortion_model="plumb_bob",
        roi=types["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        ),
        binning_x=0,
        binning_y=0,
    )
    lower = "K" not in types["sensor_msgs/msg/CameraInfo"].__dataclass_fields__
    info_kwargs.update(
        {
            ("d" if lower else "D"): np.zeros(5),
            ("k" if lower else "K"): np.array(k),
            ("r" if lower else "R"): np.eye(3).ravel(),
            ("p" if lower else "P"): np.zeros(12),
        }
    )
    messages.append(
        (T0_S * 1000, INFO, "sensor_msgs/msg/CameraInfo", types["sensor_msgs/msg/CameraInfo"](**info_kwargs))
    )
    with writer:
        connections = {}
        for t_ms, topic, msgtype, message in sorted(messages, key=lambda item: item[0]):
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=typestore)
            writer.write(connections[topic], int(t_ms * 1e6), serialize(message, msgtype))
    return path


def test_labels_are_interpolated_at_frame_times_and_outside_frames_flagged():
    labels, inside = label_frames(
        np.array([5.0, 10.0, 15.0, 30.0]), np.array([20.0, 0.0, 10.0]), np.array([2, 0, 1.0])
    )
    assert labels[:3] == pytest.approx([0.5, 1.0, 1.5]) and inside.tolist() == [True, True, True, False]


@pytest.mark.parametrize("version", [2, 1])
def test_ros_bag_frames_get_the_steering_interpolated_at_their_timestamps(tmp_path, version):
    bag = write_bag(tmp_path / ("drive" if version == 2 else "drive.bag"), version, bgr=version == 1)
    recording = ros_recording(bag, COLOR, DEPTH, DRIVE, INFO)
    assert (recording.meta["width"], recording.meta["height"]) == (WIDTH, HEIGHT)
    assert recording.meta["intrinsics"]["fx"] == 60.0 and recording.meta["intrinsics"]["cy"] == 31.5
    chunks = list(recording.chunks())
    stamps = np.concatenate([c["timestamp_ms"] for c in chunks])
    labels = np.concatenate([c["steering_rad"] for c in chunks])
    # Steering ends 300 ms before the last frame: those frames have no label and are left out.
    assert len(stamps) == 60 - 9 and "9 frames outside the steering stream" in recording.notes[0]
    # 20 ms command spacing: linear interpolation of a slow sine is within 2e-4 rad of it.
    assert labels == pytest.approx(steering_at(stamps - T0_S * 1000), abs=2e-4)
    rgb = np.concatenate([c["rgb"] for c in chunks])
    depth = np.concatenate([c["depth"] for c in chunks])
    for row, stamp in enumerate(stamps):
        index = int(round((stamp - T0_S * 1000) / FRAME_MS))
        expected_rgb, expected_depth = frame_pixels(index)
        assert np.array_equal(rgb[row], expected_rgb)  # BGR in the ROS 1 bag comes out RGB
        assert np.array_equal(depth[row], expected_depth)  # paired with its own depth frame


def test_vesc_servo_commands_are_mapped_back_to_angles(tmp_path):
    bag = write_bag(tmp_path / "drive", 2, frames=30, steering="servo")
    chunks = list(ros_recording(bag, COLOR, DEPTH, SERVO).chunks())
    stamps = np.concatenate([c["timestamp_ms"] for c in chunks])
    labels = np.concatenate([c["steering_rad"] for c in chunks])
    assert labels == pytest.approx(steering_at(stamps - T0_S * 1000), abs=1e-3)


def test_missing_topics_and_unpaired_depth_are_named(tmp_path):
    bag = write_bag(tmp_path / "drive", 2, frames=20, depth_offset_ms=20.0)  # nearest depth is 13 ms off
    with pytest.raises(SourceDataError, match="no steering topic '/ackermann'.*the bag has: /camera"):
        ros_recording(bag, COLOR, DEPTH, "/ackermann")
    with pytest.raises(SourceDataError, match="no color frame could be paired with depth"):
        ros_recording(bag, COLOR, DEPTH, DRIVE)
    with pytest.raises(SourceDataError, match="not a readable ROS 1/ROS 2 bag"):
        ros_recording(tmp_path, COLOR, DEPTH, DRIVE)


def test_a_laps_file_keeps_only_frames_inside_the_laps(tmp_path):
    from edge.data.__main__ import main

    bag = write_bag(tmp_path / "drive", 2, frames=60)
    # Frames at 0, 33.3 … ms: lap 0 = frames 3..14, lap 1 = frames 20..40 (last labelled: 50).
    (tmp_path / "drive.laps.csv").write_text("start_s,end_s\n0.09,0.49\n0.65,1.35\n")
    argv = ["build", str(bag), "--out", str(tmp_path / "dataset"), "--downscale", "2"]
    argv += ["--color-topic", COLOR, "--depth-topic", DEPTH, "--steering-topic", DRIVE]
    assert main(argv) == 0
    manifest = json.loads((tmp_path / "dataset" / "manifest.json").read_text())
    (recording,) = manifest["recordings"]
    assert recording["laps"] == [{"lap": 0, "frames": 12}, {"lap": 1, "frames": 21}]
    assert [shard["frames"] for shard in manifest["shards"]] == [12, 21]  # one lap per shard
    with np.load(tmp_path / "dataset" / manifest["shards"][1]["file"]) as shard:
        assert shard["lap"].tolist() == [1] * 21 and shard["rgb"].shape == (21, HEIGHT // 2, WIDTH // 2, 3)


def test_realsense_recording_with_a_steering_log(tmp_path, monkeypatch):
    from benchmarks.mock_devices import record
    from edge.data.formats.realsense import realsense_recording
    from edge.preprocess import FrameSpec
    from runtime.errors import SourceEnded
    from runtime.realsense import RecordingSource

    recording_path = tmp_path / "drive.db3"
    record(recording_path, FrameSpec(raw_width=424, raw_height=240, downscale=2), 12)
    stamps = []
    with RecordingSource(recording_path) as source:
        while True:
            try:
                stamps.append(source.read(1.0).timestamp_ms)
            except SourceEnded:
                break
    log = tmp_path / "steering.csv"
    times = np.linspace(stamps[0] - 200, stamps[-1] + 50, 40)
    log.write_text("timestamp_ms,steering_rad\n" + "".join(f"{t},{0.001 * (t - stamps[0])}\n" for t in times))
    recording = realsense_recording(recording_path, log)
    # librealsense's player often loses the first framesets of a recording, differently on each
    # play: count what the build's own play delivers. The log reaches six frames before the first
    # frame of the play above and one past its last, so every frame played is labelled.
    played = []
    read = RecordingSource.read

    def counted(source, timeout_s):
        frameset = read(source, timeout_s)
        played.append(frameset.timestamp_ms)
        return frameset

    monkeypatch.setattr(RecordingSource, "read", counted)
    report = build_dataset([recording], tmp_path / "dataset", downscale=2)
    assert report.frames == len(played) >= len(stamps) - 4
    manifest = json.loads((tmp_path / "dataset" / "manifest.json").read_text())
    with np.load(tmp_path / "dataset" / manifest["shards"][0]["file"]) as shard:
        assert shard["steering_rad"] == pytest.approx(0.001 * (shard["timestamp_ms"] - stamps[0]), abs=1e-5)
    bad = tmp_path / "bad.csv"
    bad.write_text("time,angle\n1,2\n")
    with pytest.raises(SourceDataError, match="columns timestamp_ms and steering_rad"):
        realsense_recording(recording_path, bad)
