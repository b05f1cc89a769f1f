"""ROS 1 (`.bag`) and ROS 2 (a directory with `metadata.yaml`) bags, read with `rosbags` (no ROS
install): color and aligned-depth `sensor_msgs/Image` topics, steering from
`ackermann_msgs/AckermannDriveStamped` (`drive.steering_angle`) or vesc_driver's
`std_msgs/Float64` servo commands (mapped back to an angle with the car's steering settings),
intrinsics from `sensor_msgs/CameraInfo`.

A bag is read twice: a first pass over the small messages (steering, depth stamps, camera
info), then the frames, each color image paired with the depth image nearest in time.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edge.data.recording import Frame, Recording, SourceDataError, labelled_chunks
from runtime.config import SteeringSettings

ROS_ACKERMANN = {
    "ackermann_msgs/msg/AckermannDrive": (
        "float32 steering_angle\nfloat32 steering_angle_velocity\nfloat32 speed\n"
        "float32 acceleration\nfloat32 jerk\n"
    ),
    "ackermann_msgs/msg/AckermannDriveStamped": "std_msgs/Header header\nAckermannDrive drive\n",
}


@dataclass(frozen=True)
class Topics:
    color: str
    depth: str | None
    steering: str
    camera_info: str | None = None


def ros_typestore():
    """ROS 2 Humble's message types plus ackermann_msgs, which rosbags does not ship."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    typestore = get_typestore(Stores.ROS2_HUMBLE)
    types = {}
    for name, text in ROS_ACKERMANN.items():
        types.update(get_types_from_msg(text, name))
    typestore.register(types)
    return typestore


def _open(path: Path, typestore):
    from rosbags.highlevel import AnyReader

    try:
        reader = AnyReader([path], default_typestore=typestore)
        reader.open()
    except Exception as error:  # rosbags raises its own error types per format
        raise SourceDataError(f"{path}: not a readable ROS 1/ROS 2 bag: {error}") from None
    return reader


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
            millimetres = np.nan_to_num(metres * 1000.0, nan=0.0, posinf=0.0, neginf=0.0)
            return millimetres.clip(0, 65535).astype(np.uint16)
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


def _steering_angle(path: Path, topic: str, message_type: str, steering: SteeringSettings) -> Callable:
    """message → steering angle (rad) for the steering topic's type."""
    if message_type.endswith("AckermannDriveStamped"):
        return lambda message: message.drive.steering_angle
    if message_type.endswith("AckermannDrive"):
        return lambda message: message.steering_angle
    if message_type.endswith(("Float64", "Float32")):
        return lambda message: steering.angle_for(message.data)
    raise SourceDataError(
        f"{path}: steering topic {topic} is {message_type}; expected "
        "ackermann_msgs/AckermannDriveStamped or std_msgs/Float64 servo commands"
    )


@dataclass
class Scan:
    """The first pass: the steering stream, the depth stamps, the intrinsics."""

    command_ms: np.ndarray
    command_rad: np.ndarray
    depth_ms: np.ndarray  # sorted
    intrinsics: dict | None


def _scan(path: Path, topics: Topics, steering: SteeringSettings, typestore) -> Scan:
    reader = _open(path, typestore)
    try:
        present = {connection.topic: connection.msgtype for connection in reader.connections}
        for role, topic in (
            ("color", topics.color),
            ("depth", topics.depth),
            ("steering", topics.steering),
            ("camera info", topics.camera_info),
        ):
            if topic is not None and topic not in present:
                raise SourceDataError(
                    f"{path}: no {role} topic {topic!r}; "
                    f"the bag has: {', '.join(sorted(present)) or 'no topics'}"
                )
        angle_of = _steering_angle(path, topics.steering, present[topics.steering], steering)
        if not sum(c.msgcount for c in reader.connections if c.topic == topics.color):
            raise SourceDataError(f"{path}: no messages on the color topic {topics.color}")
        command_ms, command_rad, depth_ms, intrinsics = [], [], [], None
        wanted = [
            c for c in reader.connections if c.topic in (topics.steering, topics.depth, topics.camera_info)
        ]
        for connection, bag_ns, raw in reader.messages(connections=wanted):
            message = reader.deserialize(raw, connection.msgtype)
            if connection.topic == topics.steering:
                command_ms.append(_stamp_ms(message, bag_ns))
                command_rad.append(float(angle_of(message)))
            elif connection.topic == topics.depth:
                depth_ms.append(_stamp_ms(message, bag_ns))
            elif intrinsics is None:
                k = np.asarray(message.k if hasattr(message, "k") else message.K, dtype=float)  # ROS 2 | 1
                intrinsics = {
                    "width": int(message.width),
                    "height": int(message.height),
                    "fx": k[0],
                    "fy": k[4],
                    "cx": k[2],
                    "cy": k[5],
                }
    finally:
        reader.close()
    if len(command_ms) < 2:
        raise SourceDataError(f"{path}: fewer than two steering messages on {topics.steering}")
    return Scan(np.array(command_ms), np.array(command_rad), np.array(sorted(depth_ms)), intrinsics)


class PairedFrames:
    """The second pass: color frames in order, each with the depth frame nearest in time (within
    `max_offset_ms`; a color frame without one is counted in `notes` and left out)."""

    def __init__(
        self, path: Path, topics: Topics, scan: Scan, typestore, notes: list[str], max_offset_ms: float
    ):
        self.path, self.topics, self.depth_ms = path, topics, scan.depth_ms
        self.typestore, self.notes, self.max_offset_ms = typestore, notes, max_offset_ms

    def __iter__(self) -> Iterator[Frame]:
        self._depth_by_ms: dict[float, np.ndarray] = {}
        self._colors: list[tuple[float, np.ndarray]] = []
        self._unpaired = self._number = 0
        topics = self.topics
        reader = _open(self.path, self.typestore)
        try:
            wanted = [c for c in reader.connections if c.topic in (topics.color, topics.depth)]
            for connection, bag_ns, raw in reader.messages(connections=wanted):
                message = reader.deserialize(raw, connection.msgtype)
                stamp = _stamp_ms(message, bag_ns)
                if connection.topic == topics.color:
                    self._colors.append((stamp, _image(message, topics.color, depth=False)))
                else:
                    self._depth_by_ms[stamp] = _image(message, topics.depth, depth=True)
                yield from self._ready(stamp)
            yield from self._ready(np.inf)
        finally:
            reader.close()
        if self._unpaired:
            self.notes.append(
                f"{self._unpaired} color frames had no depth frame within {self.max_offset_ms:.0f} ms"
            )

    def _ready(self, until_ms: float) -> Iterator[Frame]:
        """The color frames whose depth can no longer come (the bag is past them in time)."""
        while self._colors and self._colors[0][0] + self.max_offset_ms < until_ms:
            stamp, rgb = self._colors.pop(0)
            depth = None
            if self.topics.depth is not None:
                depth = self._depth_near(stamp)
                if depth is None:
                    self._unpaired += 1
                    continue
                if depth.shape != rgb.shape[:2]:
                    raise SourceDataError(
                        f"{self.path}: depth is {depth.shape[1]}×{depth.shape[0]} but color is "
                        f"{rgb.shape[1]}×{rgb.shape[0]}; use the aligned depth topic "
                        "(aligned_depth_to_color/image_raw)"
                    )
            self._number += 1
            yield rgb, depth, self._number, stamp
            for old in [key for key in self._depth_by_ms if key < stamp - 4 * self.max_offset_ms]:
                del self._depth_by_ms[old]

    def _depth_near(self, stamp: float) -> np.ndarray | None:
        if len(self.depth_ms) == 0:
            return None
        index = int(np.searchsorted(self.depth_ms, stamp))
        candidates = self.depth_ms[max(index - 1, 0) : index + 1]
        best = float(candidates[np.argmin(np.abs(candidates - stamp))])
        if abs(best - stamp) > self.max_offset_ms:
            return None
        return self._depth_by_ms.get(best)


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
    topics = Topics(color_topic, depth_topic, steering_topic, info_topic)
    typestore = ros_typestore()
    scan = _scan(path, topics, steering or SteeringSettings(), typestore)
    notes: list[str] = []
    frames = PairedFrames(path, topics, scan, typestore, notes, max_depth_offset_ms)
    # The frame size comes from the first paired color frame (read once, before the build).
    reading = iter(PairedFrames(path, topics, scan, typestore, [], max_depth_offset_ms))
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
        "intrinsics": scan.intrinsics,
        "driver": "human",
    }
    return Recording(
        str(path),
        meta,
        lambda: labelled_chunks(iter(frames), scan.command_ms, scan.command_rad, meta, notes),
        notes,
    )
