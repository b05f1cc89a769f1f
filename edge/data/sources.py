"""Where recordings come from, each turned into the same thing: a `Recording`, whose chunks
are consecutive frames with their steering labels.

- an episode directory (`edge-run --record`, teleop, `python -m edge.sim generate`): the
  labels are the commands recorded with each frame;
- a RealSense recording (`.bag` from realsense-viewer, `.db3` from librealsense ≥ 2.57) plus a
  steering log (CSV `timestamp_ms,steering_rad` or `timestamp_ms,servo`, on the camera's
  clock): played by librealsense, depth aligned to color;
- a ROS 1 (`.bag`) or ROS 2 (directory with `metadata.yaml`) bag, read with `rosbags` (no ROS
  install): color and aligned-depth `sensor_msgs/Image` topics, steering from
  `ackermann_msgs/AckermannDriveStamped` (`drive.steering_angle`) or vesc_driver's
  `std_msgs/Float64` servo commands (mapped back to an angle with the car's steering settings).

Labels for logs and bags: the steering stream is interpolated linearly at each frame's
timestamp; frames before the first or after the last command have no label and are left out.
Lap intervals: an episode's `laps_ms`, or a sidecar `RECORDING.laps.csv` (`start_s,end_s` per
lap, seconds from the first frame); without either, the whole recording is one lap.
"""

from __future__ import annotations

import csv
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from edge.episodes import EpisodeError, iter_chunks, read_episode_meta
from runtime.config import SteeringSettings

CHUNK_FRAMES = 64
ROS_ACKERMANN = {
    "ackermann_msgs/msg/AckermannDrive": (
        "float32 steering_angle\nfloat32 steering_angle_velocity\nfloat32 speed\n"
        "float32 acceleration\nfloat32 jerk\n"
    ),
    "ackermann_msgs/msg/AckermannDriveStamped": "std_msgs/Header header\nAckermannDrive drive\n",
}


class SourceDataError(Exception):
    """A recording cannot be read as training data; the message names it and the problem."""


@dataclass
class Recording:
    """One drive: `meta` (width, height, depth_units_m, depth_aligned_to_color, intrinsics,
    driver, track, direction, laps_ms) and `chunks()`, which yields dicts of `rgb` uint8
    [n, H, W, 3], `depth` uint16 [n, H, W] (optional), `steering_rad` float32, `frame_number`
    int64 and `timestamp_ms` float64, in time order."""

    source: str
    meta: dict
    chunks: Callable[[], Iterator[dict[str, np.ndarray]]]
    notes: list[str] = field(default_factory=list)


def label_frames(
    frame_ms: np.ndarray, command_ms: np.ndarray, command_rad: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Steering at each frame timestamp, linearly interpolated in the command stream; and
    which frames lie inside the stream (the others have no label)."""
    order = np.argsort(command_ms, kind="stable")
    command_ms, command_rad = np.asarray(command_ms)[order], np.asarray(command_rad)[order]
    labels = np.interp(frame_ms, command_ms, command_rad).astype(np.float32)
    inside = (frame_ms >= command_ms[0]) & (frame_ms <= command_ms[-1])
    return labels, inside


def read_laps_csv(path: Path) -> list[list[float]]:
    """`start_s,end_s` rows (seconds from the recording's first frame) → [[start_s, end_s], …]."""
    laps = []
    try:
        with path.open() as file:
            for number, row in enumerate(csv.reader(file), start=1):
                if not row or row[0].strip().startswith("#") or row[0].strip() == "start_s":
                    continue
                start, end = float(row[0]), float(row[1])
                if end <= start:
                    raise ValueError(f"line {number}: the lap ends before it starts")
                laps.append([start, end])
    except (ValueError, IndexError) as error:
        raise SourceDataError(f"{path}: not a laps file (start_s,end_s per line): {error}") from None
    return laps


def _sidecar_laps(path: Path) -> Path | None:
    sidecar = path.with_name(path.name + ".laps.csv")
    return sidecar if sidecar.is_file() else None


def episode_recording(directory: Path) -> Recording:
    try:
        meta = read_episode_meta(directory)
    except EpisodeError as error:
        raise SourceDataError(str(error)) from None

    def chunks() -> Iterator[dict[str, np.ndarray]]:
        try:
            for chunk in iter_chunks(directory):
                yield {
                    key: chunk[key]
                    for key in ("rgb", "depth", "steering_rad", "frame_number", "timestamp_ms")
                    if key in chunk
                }
        except EpisodeError as error:
            raise SourceDataError(str(error)) from None

    return Recording(str(directory), dict(meta), chunks)


def read_steering_log(path: Path, steering: SteeringSettings) -> tuple[np.ndarray, np.ndarray]:
    """CSV with a header: `timestamp_ms` and `steering_rad` (or `servo`, mapped back)."""
    if not path.is_file():
        raise SourceDataError(f"{path}: no such steering log")
    try:
        with path.open() as file:
            rows = list(csv.DictReader(file))
        times = np.array([float(row["timestamp_ms"]) for row in rows])
        if rows and "steering_rad" in rows[0]:
            angles = np.array([float(row["steering_rad"]) for row in rows])
        else:
            angles = np.array([steering.angle_for(float(row["servo"])) for row in rows])
    except (KeyError, ValueError, TypeError) as error:
        raise SourceDataError(
            f"{path}: a steering log is CSV with a header and columns timestamp_ms and steering_rad "
            f"(or servo): {error}"
        ) from None
    if len(times) < 2:
        raise SourceDataError(f"{path}: fewer than two steering commands")
    return times, angles


def _labelled_chunks(
    frames: Iterator[tuple[np.ndarray, np.ndarray | None, int, float]],
    command_ms: np.ndarray,
    command_rad: np.ndarray,
    recording: Recording,
) -> Iterator[dict[str, np.ndarray]]:
    """Groups (rgb, depth, frame number, timestamp) into labelled chunks; unlabelled frames
    are counted in the recording's notes and left out. Sets `meta["first_frame_ms"]`."""
    pending: list = []
    unlabelled = 0

    def flush() -> dict[str, np.ndarray]:
        timestamps = np.array([item[3] for item in pending], np.float64)
        labels, inside = label_frames(timestamps, command_ms, command_rad)
        chunk = {
            "rgb": np.stack([item[0] for item in pending])[inside],
            "steering_rad": labels[inside],
            "frame_number": np.array([item[2] for item in pending], np.int64)[inside],
            "timestamp_ms": timestamps[inside],
        }
        if pending[0][1] is not None:
            chunk["depth"] = np.stack([item[1] for item in pending])[inside]
        pending.clear()
        return chunk, int((~inside).sum())

    for item in frames:
        recording.meta.setdefault("first_frame_ms", item[3])
        pending.append(item)
        if len(pending) == CHUNK_FRAMES:
            chunk, missing = flush()
            unlabelled += missing
            if len(chunk["rgb"]):
                yield chunk
    if pending:
        chunk, missing = flush()
        unlabelled += missing
        if len(chunk["rgb"]):
            yield chunk
    if unlabelled:
        recording.notes.append(
            f"{unlabelled} frames outside the steering stream have no label and were left out"
        )


def realsense_recording(
    path: Path, steering_log: Path, steering: SteeringSettings | None = None
) -> Recording:
    """A RealSense .bag/.db3 played by librealsense (depth aligned to color) + a steering log."""
    from runtime.errors import SourceEnded, SourceError
    from runtime.realsense import RecordingSource

    command_ms, command_rad = read_steering_log(steering_log, steering or SteeringSettings())
    try:
        with RecordingSource(path) as source:
            info = source.info
    except SourceError as error:
        raise SourceDataError(str(error)) from None
    meta = {
        "source": f"RealSense recording {path.name}",
        "width": info.width,
        "height": info.height,
        "fps": info.fps,
        "depth_units_m": info.depth_units_m,
        "depth_aligned_to_color": True,
        "intrinsics": info.intrinsics.to_dict() if info.intrinsics else None,
        "driver": "human",
    }
    recording = Recording(str(path), meta, lambda: iter(()))

    def frames() -> Iterator[tuple]:
        with RecordingSource(path) as source:
            while True:
                try:
                    frameset = source.read(1.0)
                except SourceEnded:
                    return
                yield frameset.rgb, frameset.depth, frameset.frame_number, frameset.timestamp_ms

    recording.chunks = lambda: _labelled_chunks(frames(), command_ms, command_rad, recording)
    return recording


def _stamp_ms(message, bag_ns: int) -> float:
    header = getattr(message, "header", None)
    if header is not None and (header.stamp.sec or header.stamp.nanosec):
        return header.stamp.sec * 1e3 + header.stamp.nanosec * 1e-6
    return bag_ns * 1e-6


def _image(message, topic: str, depth: bool) -> np.ndarray:
    encoding = message.encoding.lower()
    height, width, step = message.height, message.width, message.step
    data = np.frombuffer(message.data, np.uint8)
    if depth:
        if encoding in ("16uc1", "mono16"):
            row = data.reshape(height, step)[:, : width * 2]
            array = row.copy().view("<u2" if not message.is_bigendian else ">u2").astype(np.uint16)
            return array.reshape(height, width)
        if encoding == "32fc1":  # metres → millimetres, NaN/inf → 0 (no data)
            metres = data.reshape(height, step)[:, : width * 4].copy().view("<f4").reshape(height, width)
            return (
                np.nan_to_num(metres * 1000.0, nan=0.0, posinf=0.0, neginf=0.0)
                .clip(0, 65535)
                .astype(np.uint16)
            )
        raise SourceDataError(f"{topic}: depth encoding {message.encoding!r} is not 16UC1, mono16 or 32FC1")
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4}.get(encoding)
    if channels is None:
        raise SourceDataError(
            f"{topic}: color encoding {message.encoding!r} is not rgb8, bgr8, rgba8 or bgra8"
        )
    pixels = data.reshape(height, step)[:, : width * channels].reshape(height, width, channels)
    if encoding.startswith("bgr"):
        pixels = pixels[..., 2::-1]
    return np.ascontiguousarray(pixels[..., :3])


def _ros_typestore():
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    typestore = get_typestore(Stores.ROS2_HUMBLE)
    types = {}
    for name, text in ROS_ACKERMANN.items():
        types.update(get_types_from_msg(text, name))
    typestore.register(types)
    return typestore


def ros_recording(
    path: Path,
    color_topic: str,
    depth_topic: str | None,
    steering_topic: str,
    info_topic: str | None = None,
    steering: SteeringSettings | None = None,
    max_depth_offset_ms: float = 8.0,
) -> Recording:
    """A ROS 1 or ROS 2 bag. Depth must already be aligned to color (the realsense2_camera
    topic `aligned_depth_to_color/image_raw`): same size, paired by nearest timestamp within
    `max_depth_offset_ms`."""
    from rosbags.highlevel import AnyReader

    steering = steering or SteeringSettings()
    typestore = _ros_typestore()
    try:
        reader = AnyReader([path], default_typestore=typestore)
        reader.open()
    except Exception as error:  # rosbags raises its own error types per format
        raise SourceDataError(f"{path}: not a readable ROS 1/ROS 2 bag: {error}") from None
    try:
        topics = {connection.topic: connection.msgtype for connection in reader.connections}
        for role, topic in (
            ("color", color_topic),
            ("depth", depth_topic),
            ("steering", steering_topic),
            ("camera info", info_topic),
        ):
            if topic is not None and topic not in topics:
                raise SourceDataError(
                    f"{path}: no {role} topic {topic!r}; "
                    f"the bag has: {', '.join(sorted(topics)) or 'no topics'}"
                )
        steering_type = topics[steering_topic]
        if steering_type.endswith("AckermannDriveStamped"):

            def angle_of(message):
                return message.drive.steering_angle
        elif steering_type.endswith("AckermannDrive"):

            def angle_of(message):
                return message.steering_angle
        elif steering_type.endswith(("Float64", "Float32")):

            def angle_of(message):
                return steering.angle_for(message.data)
        else:
            raise SourceDataError(
                f"{path}: steering topic {steering_topic} is {steering_type}; expected "
                "ackermann_msgs/AckermannDriveStamped or std_msgs/Float64 servo commands"
            )
        command_ms, command_rad = [], []
        depth_ms, intrinsics = [], None
        wanted = [c for c in reader.connections if c.topic in (steering_topic, depth_topic, info_topic)]
        for connection, bag_ns, raw in reader.messages(connections=wanted):
            if connection.topic == steering_topic:
                message = reader.deserialize(raw, connection.msgtype)
                command_ms.append(_stamp_ms(message, bag_ns))
                command_rad.append(float(angle_of(message)))
            elif connection.topic == depth_topic:
                depth_ms.append(_stamp_ms(reader.deserialize(raw, connection.msgtype), bag_ns))
            elif intrinsics is None:
                info = reader.deserialize(raw, connection.msgtype)
                k = np.asarray(info.k if hasattr(info, "k") else info.K, dtype=float)  # ROS 2 | ROS 1
                intrinsics = {
                    "width": int(info.width),
                    "height": int(info.height),
                    "fx": k[0],
                    "fy": k[4],
                    "cx": k[2],
                    "cy": k[5],
                }
        color_count = sum(c.msgcount for c in reader.connections if c.topic == color_topic)
    finally:
        reader.close()
    if len(command_ms) < 2:
        raise SourceDataError(f"{path}: fewer than two steering messages on {steering_topic}")
    if color_count == 0:
        raise SourceDataError(f"{path}: no messages on the color topic {color_topic}")

    depth_ms_array = np.array(sorted(depth_ms))
    notes: list[str] = []

    def frames() -> Iterator[tuple]:
        reader = AnyReader([path], default_typestore=typestore)
        reader.open()
        try:
            wanted = [c for c in reader.connections if c.topic in (color_topic, depth_topic)]
            depth_by_ms: dict[float, np.ndarray] = {}
            colors: list[tuple[float, np.ndarray]] = []
            unpaired = 0
            number = 0

            def pair_ready(until_ms: float) -> Iterator[tuple]:
                nonlocal unpaired, number
                while colors and colors[0][0] + max_depth_offset_ms < until_ms:
                    stamp, rgb = colors.pop(0)
                    depth = None
                    if depth_topic is not None:
                        best = _nearest(depth_ms_array, stamp)
                        if best is None or abs(best - stamp) > max_depth_offset_ms or best not in depth_by_ms:
                            unpaired += 1
                            continue
                        depth = depth_by_ms[best]
                        if depth.shape != rgb.shape[:2]:
                            raise SourceDataError(
                                f"{path}: depth is {depth.shape[1]}×{depth.shape[0]} but color is "
                                f"{rgb.shape[1]}×{rgb.shape[0]}; use the aligned depth topic "
                                "(aligned_depth_to_color/image_raw)"
                            )
                    number += 1
                    yield rgb, depth, number, stamp
                    for old in [key for key in depth_by_ms if key < stamp - 4 * max_depth_offset_ms]:
                        del depth_by_ms[old]

            for connection, bag_ns, raw in reader.messages(connections=wanted):
                message = reader.deserialize(raw, connection.msgtype)
                stamp = _stamp_ms(message, bag_ns)
                if connection.topic == color_topic:
                    colors.append((stamp, _image(message, color_topic, depth=False)))
                else:
                    depth_by_ms[stamp] = _image(message, depth_topic, depth=True)
                yield from pair_ready(stamp)
            yield from pair_ready(np.inf)
            if unpaired:
                notes.append(
                    f"{unpaired} color frames had no depth frame within {max_depth_offset_ms:.0f} ms"
                )
        finally:
            reader.close()

    # The frame size comes from the first paired color frame (read once, before the build).
    reading = frames()
    first = next(reading, None)
    reading.close()
    if first is None:
        raise SourceDataError(f"{path}: no color frame could be paired with depth on {depth_topic}")
    height, width = first[0].shape[:2]
    meta = {
        "source": f"ROS bag {path.name}",
        "width": width,
        "height": height,
        "depth_units_m": 0.001,
        "depth_aligned_to_color": depth_topic is not None,
        "intrinsics": intrinsics,
        "driver": "human",
    }
    command = (np.array(command_ms), np.array(command_rad))
    recording = Recording(str(path), meta, lambda: iter(()), notes)
    recording.chunks = lambda: _labelled_chunks(frames(), *command, recording)
    return recording


def _nearest(sorted_ms: np.ndarray, stamp: float) -> float | None:
    if len(sorted_ms) == 0:
        return None
    index = int(np.searchsorted(sorted_ms, stamp))
    candidates = sorted_ms[max(index - 1, 0) : index + 1]
    return float(candidates[np.argmin(np.abs(candidates - stamp))])


def with_laps(recording: Recording, path: Path) -> Recording:
    """Lap intervals (`meta["laps_s"]`, seconds from the first frame) from the sidecar
    `PATH.laps.csv` when there is one."""
    sidecar = _sidecar_laps(path)
    if sidecar is not None:
        recording.meta["laps_s"] = read_laps_csv(sidecar)
    return recording
