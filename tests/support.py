"""What the tests share: the VESC's end of a pseudo-terminal, decoded here from the raw bytes
(`RawVesc`), fakes (a frame source, a scripted policy, a gamepad), recorded episodes and test
images. The librealsense software camera is the benchmark's `benchmarks.mock_devices`."""

from __future__ import annotations

import binascii
import os
import select
import struct
import tempfile
import threading
import time

import numpy as np
from PIL import Image

from edge.preprocess import FrameSpec
from edge.synthetic_frames import synthetic_frames
from runtime.errors import SourceStalled
from runtime.frames import Frameset, SourceInfo
from runtime.record import EpisodeRecorder
from runtime.vesc import Command

NEUTRAL = 0.5304  # the F1TENTH default servo for a straight wheel
STOP_WITHIN_S = 0.150


class RawVesc:
    """The far end of a pseudo-terminal that plays the VESC, decoding what edge-run writes from
    the raw bytes, independently of the runtime's own protocol code: a packet is 0x02, length,
    payload, CRC-16/XMODEM (binascii.crc_hqx), 0x03; duty is id 5 (int32 / 100000), servo id
    12 (int16 / 1000), ERPM id 8, brake id 7 (int32 mA). It answers the firmware and timeout
    requests (ids 0, 17) like firmware 6.02 with a 250 ms timeout, and COMM_GET_VALUES (id 4)
    with `voltage_v`, `fault_code` and an ERPM of `erpm_per_duty` × the last duty. `port` is a
    link to the pseudo-terminal, as udev's /dev/sensors/vesc is to the tty: `vanish()` pulls the
    cable (the tty goes away), `replug()` puts a new one behind the same link. `paused` stops it
    reading (writes then block).
    """

    def __init__(self, answer: bool = True):
        self.answer = answer
        self.voltage_v, self.fault_code = 12.0, 0
        self.erpm_per_duty, self._duty = 0.0, 0.0
        self.timeout_ms = 250
        self.paused = False
        self.messages: list[tuple[float, str, float]] = []  # (arrival, kind, value)
        self.raw = bytearray()
        self._lock = threading.Lock()

    def __enter__(self) -> RawVesc:
        self._directory = tempfile.mkdtemp(prefix="raw-vesc-")
        self.port = os.path.join(self._directory, "vesc")
        self._running = False
        self.replug()
        return self

    def __exit__(self, *exc) -> None:
        self.vanish()
        os.unlink(self.port)
        os.rmdir(self._directory)

    def replug(self) -> None:
        """A new pseudo-terminal behind `port`."""
        self.vanish()
        self.master, self._slave = os.openpty()
        os.set_blocking(self.master, False)
        link = self.port + ".new"
        os.symlink(os.ttyname(self._slave), link)
        os.replace(link, self.port)
        self._running = True
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def vanish(self) -> None:
        """The cable is pulled: both ends close, the tty goes away."""
        if self._running:
            self._running = False
            self._thread.join()
            os.close(self._slave)
            os.close(self.master)

    def _read(self) -> None:
        buffer = b""
        while self._running:
            if self.paused or not select.select([self.master], [], [], 0.02)[0]:
                time.sleep(0.001)
                continue
            try:
                chunk = os.read(self.master, 65536)
            except OSError:
                continue
            now = time.monotonic()
            self.raw += chunk
            buffer += chunk
            while True:
                start = buffer.find(b"\x02")
                if start < 0 or len(buffer) < start + 2:
                    break
                length = buffer[start + 1]
                end = start + 2 + length + 3
                if len(buffer) < end:
                    break
                payload = buffer[start + 2 : start + 2 + length]
                crc, terminator = struct.unpack(">HB", buffer[end - 3 : end])
                if terminator != 3 or binascii.crc_hqx(payload, 0) != crc:
                    buffer = buffer[start + 1 :]
                    continue
                buffer = buffer[end:]
                self._on_payload(now, payload)

    def _on_payload(self, now: float, payload: bytes) -> None:
        kind, value = {
            5: ("duty", lambda b: struct.unpack(">i", b)[0] / 100000),
            12: ("servo", lambda b: struct.unpack(">h", b)[0] / 1000),
            8: ("erpm", lambda b: float(struct.unpack(">i", b)[0])),
            7: ("brake", lambda b: struct.unpack(">i", b)[0] / 1000),
        }.get(payload[0], (f"id{payload[0]}", lambda b: 0.0))
        with self._lock:
            self.messages.append((now, kind, value(payload[1:])))
        if kind == "duty":
            self._duty = self.messages[-1][2]
        if self.answer and len(payload) == 1:
            self._reply(payload[0])

    def _reply(self, message_id: int) -> None:
        if message_id == 0:  # firmware 6.02, hardware "raw"
            body = bytes([0, 6, 2]) + b"raw\0"
        elif message_id == 17:  # layout signature, controller id, timeout 250 ms, brake 0 A
            body = struct.pack(">BIBII", 17, 982638166, 0, self.timeout_ms, 0)
        elif message_id == 4:
            body = bytes([4]) + struct.pack(
                ">hhiiiihihiiiiiiB", 250, 250, 0, 0, 0, 0, 0, round(self._duty * self.erpm_per_duty),
                round(self.voltage_v * 10),
                0, 0, 0, 0, 0, 0, self.fault_code,
            )  # fmt: skip
        else:
            return
        packet = bytes([2, len(body)]) + body + struct.pack(">HB", binascii.crc_hqx(body, 0), 3)
        try:
            os.write(self.master, packet)
        except OSError:
            pass

    def of(self, kind: str) -> list[tuple[float, float]]:
        """(arrival time, value) of every message of `kind`: duty, servo, erpm, brake."""
        with self._lock:
            return [(when, value) for when, k, value in self.messages if k == kind]

    def wait_for(self, predicate, timeout_s: float = 10.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate(self):
                return True
            time.sleep(0.005)
        return False

    def moving(self) -> bool:
        return any(duty != 0 for _, duty in self.of("duty"))

    def _first_stop_index(self, since: float) -> int | None:
        """Index in `messages` of the first zero duty followed by the neutral servo after `since`."""
        with self._lock:
            messages = list(self.messages)
        zero_at = None
        for index, (when, kind, value) in enumerate(messages):
            if when < since:
                continue
            if kind == "duty":
                zero_at = index if value == 0 else None
            elif kind == "servo" and zero_at is not None and abs(value - NEUTRAL) < 1e-3:
                return zero_at
        return None

    def first_stop_after(self, since: float) -> float | None:
        """Arrival of the first zero duty followed by the neutral servo after `since`."""
        index = self._first_stop_index(since)
        return None if index is None else self.messages[index][0]

    def duty_after_stop(self, since: float) -> list[float]:
        """Every duty written after the first stop after `since`, in the order written (messages
        that arrive together share a time; their order tells which came first)."""
        index = self._first_stop_index(since)
        with self._lock:
            return [value for _, kind, value in self.messages[index:] if kind == "duty"]

    def stop_delay(self, since: float, within_s: float = 2.0) -> float:
        """Seconds from `since` to the first stop after it (waits for it up to `within_s`)."""
        assert self.wait_for(lambda w: w.first_stop_after(since) is not None, within_s), "no stop on the wire"
        return self.first_stop_after(since) - since

    def duty_after(self, since: float) -> list[float]:
        return [duty for when, duty in self.of("duty") if when > since]

    def ends_stopped(self) -> bool:
        duty, servo = self.of("duty"), self.of("servo")
        return bool(duty) and duty[-1][1] == 0.0 and abs(servo[-1][1] - NEUTRAL) < 1e-3


def assert_stopped_for_good(wire: RawVesc, event_s: float) -> None:
    """The first stop after the event came within STOP_WITHIN_S, and no duty but zero after it."""
    assert wire.stop_delay(event_s) <= STOP_WITHIN_S
    after = wire.duty_after_stop(event_s)
    assert after and all(duty == 0 for duty in after), after


class FakeSource:
    """Synthetic framesets at `fps`; after `stall_after` frames it delivers nothing more
    (each read then waits its timeout and raises SourceStalled)."""

    def __init__(
        self,
        spec: FrameSpec,
        fps: float = 30.0,
        stall_after: int | None = None,
        skip_every: int = 0,
    ):
        self.spec, self.fps, self.stall_after, self.skip_every = spec, fps, stall_after, skip_every
        self.info = SourceInfo(
            "fake camera", spec.raw_width, spec.raw_height, fps, True, True, spec.depth_units_m
        )
        self._frames = list(synthetic_frames(spec, 4, seed=3))
        self.delivered = 0
        self.reopened = 0
        self._number = 0

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        pass

    def read(self, timeout_s: float) -> Frameset:
        if self.stall_after is not None and self.delivered >= self.stall_after:
            time.sleep(timeout_s)
            raise SourceStalled("fake camera stalled")
        time.sleep(1.0 / self.fps)
        self._number += 1
        if self.skip_every and self._number % self.skip_every == 0:
            self._number += 1  # a dropped frame: a gap in the frame numbers
        rgb, depth = self._frames[self.delivered % len(self._frames)]
        self.delivered += 1
        return Frameset(rgb, depth, self._number, self._number * 1000.0 / self.fps)

    def reopen(self) -> bool:
        self.reopened += 1
        return False


class ScriptedPolicy:
    """Returns scripted steering values (repeating the last); can raise or hang on a step. It
    fits a session like the exported model does."""

    throttle = 1.0
    name = "scripted policy"
    uses_depth = True
    steering_limits_rad = (-1.0, 1.0)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        pass

    def check_source(self, info) -> None:
        pass

    def __init__(self, values, raise_at: int | None = None, hang_at: int | None = None, hang_s: float = 0.5):
        self.values, self.raise_at, self.hang_at, self.hang_s = (
            list(values),
            raise_at,
            hang_at,
            hang_s,
        )
        self.calls = 0
        self.resets = 0

    def step(self, frameset) -> float:
        index = self.calls
        self.calls += 1
        if index == self.raise_at:
            raise RuntimeError("injected policy failure")
        if index == self.hang_at:
            time.sleep(self.hang_s)
        return self.values[min(index, len(self.values) - 1)]

    def reset(self) -> None:
        self.resets += 1


def record_episode(
    root, frames: int, seed: int, steering_offset: float = 0.0, spec: FrameSpec | None = None, info=None
):
    """An episode of `frames` synthetic framesets with steering 0.01 rad more each frame (from
    a source described by `info`, by default a synthetic camera with aligned depth); returns
    (its directory, the (rgb, depth) pairs recorded)."""
    spec = spec or FrameSpec(raw_width=424, raw_height=240, downscale=2)
    info = info or SourceInfo("synthetic camera", spec.raw_width, spec.raw_height, 30.0, True, True, 0.001)
    pairs = list(synthetic_frames(spec, frames, seed=seed))
    with EpisodeRecorder(root, info, driver="expert", extra={"track": f"t{seed}"}) as recorder:
        for index, (rgb, depth) in enumerate(pairs):
            steering = steering_offset + 0.01 * index
            recorder.write(
                Frameset.of(rgb, depth, index + 1, index * 33.3), steering, Command(servo=0.5, duty=0.05)
            )
    return recorder.directory, pairs


def hard_edges_image(seed: int = 0) -> np.ndarray:
    """Saturated stripes and a checkerboard with noise: Lanczos ringing clips at 0 and 255."""
    rng = np.random.default_rng(seed)
    rows, cols = np.mgrid[0:480, 0:848]
    image = np.stack(
        (
            (cols * 0.3 + 40 * np.sin(rows / 17.0)) % 256,
            (rows * 0.5 + (cols // 64) * 20) % 256,
            ((cols + rows) // 8 % 2) * 200 + 20,
        ),
        axis=-1,
    )
    return np.clip(image + rng.normal(0, 12, image.shape), 0, 255).astype(np.uint8)


def pillow_lanczos(rgb: np.ndarray, factor: int) -> np.ndarray:
    """Pillow's own Lanczos downscale: the outside reference for `edge.preprocess`."""
    height, width = rgb.shape[:2]
    return np.asarray(Image.fromarray(rgb).resize((width // factor, height // factor), Image.LANCZOS))
