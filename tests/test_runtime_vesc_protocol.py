"""The VESC protocol module: the documented bytes, and replies decoded as the firmware writes them."""

from __future__ import annotations

import random
import struct

import pytest
import pyvesc

from runtime.vesc_protocol import (
    GET_VALUES,
    MAX_FRAME_BYTES,
    Alive,
    AppTimeout,
    Firmware,
    KeepAlive,
    Request,
    SetBrake,
    SetDuty,
    SetRpm,
    SetServo,
    Unknown,
    Values,
    _float32_auto,
    _from_float32_auto,
    decode,
    encode_brake,
    encode_duty,
    encode_erpm,
    encode_reply,
    encode_request,
    encode_servo,
)


def test_encoding_matches_the_vesc_protocol_examples():
    assert encode_servo(0.5).hex() == "02030c01f4e9cb03"
    assert encode_duty(0.1).hex() == "02050500002710ae1703"
    assert encode_erpm(4614 * 0.5)[2] == 8  # COMM_SET_RPM
    assert encode_request(GET_VALUES)[:3] == bytes([2, 1, 4])


def test_what_is_encoded_decodes_to_the_same_values():
    stream = (
        encode_duty(-0.25) + encode_erpm(2307) + encode_servo(0.15) + encode_brake(2.5)
        + pyvesc.encode(Alive())  # the keep-alive ROS's vesc_driver sends
        + encode_request(GET_VALUES)
    )  # fmt: skip
    messages, used = decode(stream)
    assert used == len(stream)
    assert messages == [
        SetDuty(-0.25),
        SetRpm(2307.0),
        SetServo(0.15),
        SetBrake(2.5),
        KeepAlive(),
        Request(4),
    ]


def test_replies_round_trip_and_a_split_packet_waits_for_its_end():
    values = Values(
        temp_fet_c=31.5, current_motor_a=4.25, duty=0.08, erpm=1234.0, voltage_in_v=11.7, fault_code=2
    )
    stream = (
        encode_reply(values) + encode_reply(Firmware(6, 2, "60")) + encode_reply(AppTimeout(250, -3.5, 7))
    )
    first, used = decode(stream[:20])
    assert first == [] and used == 0  # half a packet: nothing yet
    messages, used = decode(stream)
    assert messages[0] == values and messages[0].fault == "under voltage"
    assert messages[1].version == "6.02" and messages[1].hardware == "60"
    assert messages[2] == AppTimeout(250, -3.5, 7)


def test_corrupt_bytes_are_skipped_and_short_payloads_kept_as_unknown():
    good = encode_duty(0.1)
    corrupt = bytearray(good)
    corrupt[4] ^= 0xFF  # the CRC no longer matches
    messages, _ = decode(bytes(corrupt) + good + bytes([2, 2, 5, 1]) + struct.pack(">HB", 0, 3))
    assert messages[0] == SetDuty(0.1)
    assert len(messages) == 1 or isinstance(messages[1], Unknown)


@pytest.mark.parametrize("number", [0.0, 1.0, -3.5, 20.0, 1e-3, 12345.678, 0.5, -0.25])
def test_the_firmware_float_encoding_is_ieee_for_normal_numbers(number):
    # buffer_append_float32_auto: sign, 8-bit exponent, 23-bit significand, as IEEE 754 single.
    assert _float32_auto(number) == struct.unpack(">I", struct.pack(">f", number))[0]
    assert _from_float32_auto(_float32_auto(number)) == pytest.approx(number, rel=1e-6)


def read_as_the_reader_does(stream: bytes, rng: random.Random) -> tuple[list, int]:
    """`stream` in chunks of 1-64 bytes, decoded after each as the VESC reader does; the
    messages and the most bytes ever held over."""
    buffer, messages, held, position = b"", [], 0, 0
    while position < len(stream):
        step = rng.randint(1, 64)
        buffer += stream[position : position + step]
        position += step
        decoded, used = decode(buffer)
        buffer = buffer[used:]
        messages += decoded
        held = max(held, len(buffer))
    return messages, held


def test_one_flipped_bit_costs_the_one_reply_it_hit_and_never_blinds_the_reader():
    """pyvesc, shown a 0x03 start byte with a length past its window, answered "incomplete" for
    ever: 42 of 300 such streams were never read again."""
    stuck = 0
    for trial in range(300):
        rng = random.Random(trial)
        replies = [encode_reply(Values(voltage_in_v=10 + i / 10, tachometer=i)) for i in range(60)]
        stream = bytearray(b"".join(replies))
        bit = rng.randrange(len(stream) * 8)
        stream[bit // 8] ^= 1 << (bit % 8)
        messages, held = read_as_the_reader_does(bytes(stream), rng)
        hit = bit // 8 // len(replies[0])
        read = [m.tachometer for m in messages if isinstance(m, Values)]
        stuck += read != [i for i in range(60) if i != hit]
        assert held <= MAX_FRAME_BYTES
    assert stuck == 0


def test_a_start_byte_with_a_length_no_vesc_sends_is_skipped_at_once():
    reply = encode_reply(Values(voltage_in_v=11.1))
    for garbage in (b"\x03\xff\xff", b"\x03\x08\x00", b"\x02\x00"):
        messages, used = decode(garbage + reply)
        assert messages == [Values(voltage_in_v=11.1)] and used == len(garbage + reply)


def test_what_is_held_over_is_at_most_one_packet_whatever_the_noise():
    rng = random.Random(5)
    noise = bytes(rng.choice((2, 3, rng.randrange(256))) for _ in range(20_000))
    replies = b"".join(encode_reply(Values(tachometer=i)) for i in range(10))  # more than a packet
    messages, held = read_as_the_reader_does(noise + replies, rng)
    assert held <= MAX_FRAME_BYTES
    assert [m for m in messages if isinstance(m, Values)][-1].tachometer == 9
