"""The VESC serial protocol as this project speaks it: the one owner of message ids, scales,
encoding and decoding. `runtime.vesc` writes it; the virtual VESC (`runtime.pty_vesc`, used by
the simulator, the benchmarks and the tests) reads it.

A packet is 0x02, length, payload, CRC16-XMODEM, 0x03 (0x03 and a 2-byte length for payloads
above 255 bytes); the payload's first byte is the message id. pyvesc frames packets and
encodes the setters it has. pyvesc 1.0.5 (the release on the package index) has no servo or
alive message, takes duty as a raw integer, decodes COMM_GET_VALUES in a layout of old firmware
and loses its place on a corrupt byte, so the missing setters are declared here with its own
message metaclass, and packets are unframed (`decode`) and payloads decoded here, following the
firmware's own code (vedderb/bldc, comm/packet.c, comm/commands.c, confgenerator.c).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import pyvesc
from PyCRC.CRCCCITT import CRCCCITT
from pyvesc.messages.base import VESCMessage
from pyvesc.messages.setters import SetCurrentBrake, SetDutyCycle, SetRPM
from pyvesc.packet.codec import frame

FW_VERSION = 0  # COMM_FW_VERSION
GET_VALUES = 4  # COMM_GET_VALUES
SET_DUTY = 5  # COMM_SET_DUTY: int32 duty × DUTY_SCALE
SET_CURRENT_BRAKE = 7  # COMM_SET_CURRENT_BRAKE: int32 mA
SET_RPM = 8  # COMM_SET_RPM: int32 electrical RPM
SET_SERVO_POS = 12  # COMM_SET_SERVO_POS: int16 position × 1000, 0 … 1
GET_APPCONF = 17  # COMM_GET_APPCONF
ALIVE = 30  # COMM_ALIVE: resets the app timeout without changing the command

DUTY_SCALE = 100_000
SERVO_SCALE = 1000
# The app configuration starts with this prefix since firmware 3.50 (confgenerator.c): a
# signature of the layout, the controller id, the communication timeout and its brake current.
APPCONF_LAYOUT_SINCE = (3, 50)

# mc_fault_code in the firmware's datatypes.h, for messages people read.
FAULT_CODES = (
    "none", "over voltage", "under voltage", "DRV", "absolute over current", "over temperature (FET)",
    "over temperature (motor)", "gate driver over voltage", "gate driver under voltage",
    "MCU under voltage", "booting from watchdog reset", "encoder SPI", "encoder sin/cos below minimum",
    "encoder sin/cos above maximum", "flash corruption", "high offset current sensor 1",
    "high offset current sensor 2", "high offset current sensor 3", "unbalanced currents", "BRK",
    "resolver LOT", "resolver DOS", "resolver LOS", "flash corruption (app config)",
    "flash corruption (motor config)", "encoder no magnet", "encoder magnet too strong", "phase filter",
    "encoder fault", "LV output fault", "encoder slip", "overspeed", "underspeed", "absolute overspeed",
)  # fmt: skip


class SetServoPosition(metaclass=VESCMessage):
    """COMM_SET_SERVO_POS, which pyvesc 1.0.5 lacks."""

    id = SET_SERVO_POS
    fields = [("servo_pos", "h", SERVO_SCALE)]


class Alive(metaclass=VESCMessage):
    """COMM_ALIVE, which pyvesc 1.0.5 lacks."""

    id = ALIVE
    fields = []


def encode_duty(duty: float) -> bytes:
    return pyvesc.encode(SetDutyCycle(int(round(duty * DUTY_SCALE))))


def encode_erpm(erpm: float) -> bytes:
    return pyvesc.encode(SetRPM(int(round(erpm))))


def encode_servo(position: float) -> bytes:
    return pyvesc.encode(SetServoPosition(position))


def encode_brake(current_a: float) -> bytes:
    return pyvesc.encode(SetCurrentBrake(int(round(current_a * 1000))))


def encode_request(message_id: int) -> bytes:
    """A request the VESC answers: FW_VERSION, GET_VALUES or GET_APPCONF."""
    return frame(bytes([message_id]))


# What travels, decoded. One type per message; `decode` tells them apart by id and length.
@dataclass(frozen=True, slots=True)
class SetDuty:
    duty: float


@dataclass(frozen=True, slots=True)
class SetRpm:
    erpm: float


@dataclass(frozen=True, slots=True)
class SetServo:
    position: float


@dataclass(frozen=True, slots=True)
class SetBrake:
    current_a: float


@dataclass(frozen=True, slots=True)
class KeepAlive:
    pass


@dataclass(frozen=True, slots=True)
class Request:
    message_id: int


@dataclass(frozen=True, slots=True)
class Values:
    """The COMM_GET_VALUES reply (the fields every firmware since 3.x sends first)."""

    temp_fet_c: float = 25.0
    temp_motor_c: float = 25.0
    current_motor_a: float = 0.0
    current_in_a: float = 0.0
    duty: float = 0.0
    erpm: float = 0.0
    voltage_in_v: float = 12.0
    tachometer: int = 0
    fault_code: int = 0

    @property
    def fault(self) -> str:
        code = self.fault_code
        return FAULT_CODES[code] if 0 <= code < len(FAULT_CODES) else f"fault code {code}"


@dataclass(frozen=True, slots=True)
class Firmware:
    """The COMM_FW_VERSION reply."""

    major: int
    minor: int
    hardware: str = ""

    @property
    def version(self) -> str:
        return f"{self.major}.{self.minor:02d}"


@dataclass(frozen=True, slots=True)
class AppTimeout:
    """What the COMM_GET_APPCONF reply says of the communication timeout: the VESC releases the
    motor (applying `brake_current_a`) after `timeout_ms` without a duty, current, RPM or alive
    message."""

    timeout_ms: int
    brake_current_a: float
    signature: int


@dataclass(frozen=True, slots=True)
class Unknown:
    message_id: int
    payload: bytes


Command = SetDuty | SetRpm | SetServo | SetBrake | KeepAlive | Request
Message = Command | Values | Firmware | AppTimeout | Unknown

# temp FET, temp motor (×10), motor and input current, id, iq (×100), duty (×1000), ERPM, input
# voltage (×10), amp and watt hours (×10⁴), tachometer, absolute tachometer, fault code.
_VALUES = struct.Struct(">hhiiiihihiiiiiiB")


def _payload(message: Message) -> bytes:
    if isinstance(message, Values):
        return bytes([GET_VALUES]) + _VALUES.pack(
            round(message.temp_fet_c * 10), round(message.temp_motor_c * 10),
            round(message.current_motor_a * 100), round(message.current_in_a * 100), 0, 0,
            round(message.duty * 1000), round(message.erpm), round(message.voltage_in_v * 10),
            0, 0, 0, 0, message.tachometer, abs(message.tachometer), message.fault_code,
        )  # fmt: skip
    if isinstance(message, Firmware):
        return bytes([FW_VERSION, message.major, message.minor]) + message.hardware.encode() + b"\0"
    if isinstance(message, AppTimeout):
        return struct.pack(
            ">BIBII", GET_APPCONF, message.signature, 0, message.timeout_ms,
            _float32_auto(message.brake_current_a),
        )  # fmt: skip
    raise TypeError(f"no encoding for {message!r}")


def encode_reply(message: Values | Firmware | AppTimeout) -> bytes:
    """A reply as the VESC sends it (the virtual VESC answers requests with these)."""
    return frame(_payload(message))


def decode(buffer: bytes) -> tuple[list[Message], int]:
    """Every complete packet in `buffer`, decoded; and how many bytes may be dropped (what is
    left is at most one packet still arriving, never more than MAX_FRAME_BYTES).

    A serial line flips bits, so nothing a corrupt byte says is trusted for long: a byte that
    starts no packet, a length no VESC packet has, a bad CRC or terminator each cost one byte,
    and decoding goes on at the next. pyvesc's own unframe is not used here: on a start byte
    with a length over its window it answered "incomplete" for ever (one flipped bit blinded
    the reader for the rest of the run), and its resynchronization recursed once per start byte.
    """
    messages, used, end = [], 0, len(buffer)
    while used < end:
        start = buffer.find(b"\x02", used)
        long_start = buffer.find(b"\x03", used)
        if start < 0 or 0 <= long_start < start:
            start = long_start
        if start < 0:
            return messages, end  # no start byte: nothing to keep
        used = start
        header = 2 if buffer[start] == 2 else 3
        if end - start < header:
            break  # the length has not arrived
        length = buffer[start + 1] if header == 2 else int.from_bytes(buffer[start + 1 : start + 3], "big")
        if not 0 < length <= MAX_PAYLOAD_BYTES:
            used = start + 1  # no VESC packet is that long: not a start byte
            continue
        size = header + length + 3
        if end - start < size:
            break  # the rest is still arriving (at most MAX_FRAME_BYTES)
        payload = bytes(buffer[start + header : start + header + length])
        crc = int.from_bytes(buffer[start + header + length : start + size - 1], "big")
        if buffer[start + size - 1] != 3 or _CRC.calculate(payload) != crc:
            used = start + 1
            continue
        messages.append(_message(payload))
        used = start + size
    return messages, used


# The firmware's PACKET_MAX_PL_LEN (comm/packet.h): no packet carries more.
MAX_PAYLOAD_BYTES = 512
MAX_FRAME_BYTES = 3 + MAX_PAYLOAD_BYTES + 3
_CRC = CRCCCITT()  # CRC16-XMODEM, the module pyvesc checks packets with


def _message(payload: bytes) -> Message:
    message_id, body = payload[0], payload[1:]
    try:
        if message_id == SET_DUTY:
            return SetDuty(struct.unpack(">i", body)[0] / DUTY_SCALE)
        if message_id == SET_RPM:
            return SetRpm(float(struct.unpack(">i", body)[0]))
        if message_id == SET_SERVO_POS:
            return SetServo(struct.unpack(">h", body)[0] / SERVO_SCALE)
        if message_id == SET_CURRENT_BRAKE:
            return SetBrake(struct.unpack(">i", body)[0] / 1000)
        if message_id == ALIVE and not body:
            return KeepAlive()
        if message_id in (FW_VERSION, GET_VALUES, GET_APPCONF) and not body:
            return Request(message_id)
        if message_id == GET_VALUES:
            fields = _VALUES.unpack_from(body)
            return Values(
                fields[0] / 10, fields[1] / 10, fields[2] / 100, fields[3] / 100, fields[6] / 1000,
                float(fields[7]), fields[8] / 10, fields[13], fields[15],
            )  # fmt: skip
        if message_id == FW_VERSION:
            hardware = body[2:].split(b"\0", 1)[0].decode("ascii", "replace")
            return Firmware(body[0], body[1], hardware)
        if message_id == GET_APPCONF:
            signature, _, timeout_ms, brake = struct.unpack_from(">IBII", body)
            return AppTimeout(timeout_ms, _from_float32_auto(brake), signature)
    except (struct.error, IndexError):
        pass  # a payload too short for its id: keep it as unknown
    return Unknown(message_id, bytes(body))


def _float32_auto(number: float) -> int:
    """The firmware's portable float encoding (buffer_append_float32_auto in util/buffer.c), of
    the number as the firmware holds it: a single-precision float."""
    number = struct.unpack("<f", struct.pack("<f", number))[0]
    if abs(number) < 1.5e-38:
        number = 0.0
    significand, exponent = math.frexp(number)
    magnitude = abs(significand)
    bits = 0
    if magnitude >= 0.5:
        bits = int((magnitude - 0.5) * 2.0 * 8388608.0)
        exponent += 126
    else:
        exponent = 0
    result = ((exponent & 0xFF) << 23) | (bits & 0x7FFFFF)
    return result | (1 << 31) if significand < 0 else result


def _from_float32_auto(word: int) -> float:
    exponent, bits = (word >> 23) & 0xFF, word & 0x7FFFFF
    significand = 0.0
    if exponent or bits:
        significand = bits / (8388608.0 * 2.0) + 0.5
        exponent -= 126
    return math.ldexp(-significand if word >> 31 else significand, exponent)
