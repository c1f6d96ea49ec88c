"""The UDP wire codec: round trips, every rejection, and fuzzing (only WireError ever escapes)."""

from __future__ import annotations

import random
import struct
import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from ltdm_msgs_py.errors import WireError

from ltdm_msgs_py import arm, wire

U32 = st.integers(0, 2**32 - 1)
SESSION = st.integers(1, 2**32 - 1)  # session ids are non-zero
U64 = st.integers(0, 2**64 - 1)
FIN = st.floats(allow_nan=False, allow_infinity=False, width=64)


def floats(n):
    return st.lists(FIN, min_size=n, max_size=n).map(np.array)


commands = st.builds(
    wire.Command, SESSION, U32, U64, st.sampled_from([0, 1, 2, 3, 4, 5, 7]), floats(wire.N_MUSCLES)
)
feedbacks = st.builds(
    wire.Feedback,
    SESSION,
    U32,
    U32,
    U32,
    U64,
    U32,
    U32,
    floats(15),
    floats(15),
    floats(15),
    floats(7),
    floats(7),
    st.lists(st.integers(0, 0xFFFF), min_size=15, max_size=15),
)
hellos = st.builds(wire.Hello, SESSION, U32, U64, st.just(1), st.integers(1, 255))
acks = st.builds(
    wire.HelloAck,
    SESSION,
    U32,
    U64,
    st.integers(0, 255),
    U32,
    st.text(alphabet="abcdefghijklmnopqrstuvwxyz-_0123456789", max_size=16),
    U32,
    st.integers(0, 255),
    st.integers(0, 255),
    st.integers(0, 65535),
)
heartbeats = st.builds(wire.Heartbeat, SESSION, U32, U64, U32, U32)
packets = st.one_of(commands, feedbacks, hellos, acks, heartbeats)


def sample_feedback(**kw):
    values = dict(
        session=7,
        seq=1,
        command_seq=0,
        status=wire.STATUS_ENABLED,
        hub_time_ns=123,
        commands_received=1,
        rx_errors=0,
        tension=np.linspace(2, 30, 15),
        motor_pos=np.linspace(-1, 1, 15),
        motor_vel=np.zeros(15),
        joint_pos=np.linspace(0, 0.5, 7),
        joint_vel=np.zeros(7),
        channel_faults=np.zeros(15, dtype=np.uint16),
    )
    values.update(kw)
    return wire.Feedback(**values)


def sample_command(**kw):
    values = dict(session=3, seq=9, host_time_ns=5, flags=wire.FLAG_ENABLE, tensions=np.full(15, 4.0))
    values.update(kw)
    return wire.Command(**values)


def recrc(body: bytes) -> bytes:
    """Fix the CRC of a (deliberately altered) datagram so a deeper check is reached."""
    return body[:-4] + struct.pack("<I", zlib.crc32(body[:-4]))


@settings(max_examples=300, deadline=None)
@given(packets)
def test_round_trip_every_type(packet):
    data = packet.encode()
    assert len(data) == wire.PACKET_SIZES[packet.TYPE]
    back = wire.decode(data)
    assert back == packet
    assert wire.decode(bytearray(data)) == packet
    assert wire.decode(memoryview(data)) == packet


def test_decoded_arrays_are_read_only_and_exact():
    fb = sample_feedback(channel_faults=[0, 1, 2, 4, 8, 16, 32, 64, 0, 0, 0, 0, 0, 0, 0xFFFF])
    back = wire.decode(bytearray(fb.encode()))
    for name in ("tension", "motor_pos", "motor_vel", "joint_pos", "joint_vel", "channel_faults"):
        arr = getattr(back, name)
        assert not arr.flags.writeable, name
        with pytest.raises(ValueError):
            arr[0] = 1
    assert back.channel_faults.dtype == np.uint16 and back.channel_faults[-1] == 0xFFFF
    np.testing.assert_array_equal(back.tension, np.linspace(2, 30, 15))
    cmd = sample_command(tensions=np.arange(15.0) + 2)
    assert not cmd.tensions.flags.writeable
    np.testing.assert_array_equal(wire.decode(cmd.encode()).tensions, np.arange(15.0) + 2)


def test_layout_matches_the_spec():
    """Sizes and offsets written in docs/wire_format.md."""
    assert wire.HEADER_SIZE == 16 and wire.CRC_SIZE == 4
    assert wire.PACKET_SIZES == {1: 36, 2: 68, 3: 36, 4: 156, 5: 548}
    data = sample_command(session=0x01020304, seq=0x0A0B0C0D).encode()
    assert data[:4] == b"LTDM" and data[4] == 1 and data[5] == wire.COMMAND
    assert struct.unpack_from("<H", data, 6)[0] == 136
    assert struct.unpack_from("<II", data, 8) == (0x01020304, 0x0A0B0C0D)
    assert struct.unpack_from("<15d", data, 32) == (4.0,) * 15
    assert struct.unpack_from("<I", data, 152)[0] == zlib.crc32(data[:152])


def test_the_spec_states_the_arms_numbers_as_the_code_has_them():
    """docs/wire_format.md spells out the channel orders and limits a hub needs: they must
    not drift from ltdm_msgs_py.arm."""
    from pathlib import Path

    doc = " ".join((Path(__file__).parents[1] / "docs" / "wire_format.md").read_text().split())

    def listed(values, fmt="{:g}"):
        return ", ".join(fmt.format(v) for v in values)

    assert listed(arm.MUSCLE_NAMES, "{}") in doc
    assert listed(arm.JOINT_NAMES, "{}") in doc
    assert f"`MAX_TENSION` {listed(arm.MAX_TENSION)} N" in doc
    assert set(arm.MIN_TENSION) == {2.0} and "`MIN_TENSION` 2 N on every channel" in doc
    ranges = ", ".join(f"[{lo:g}, {hi:g}]" for lo, hi in zip(arm.JOINT_LOWER, arm.JOINT_UPPER, strict=True))
    assert f"ranges {ranges} rad" in doc
    assert f"`SPOOL_RADIUS` {arm.SPOOL_RADIUS:g} m" in doc
    assert f"check value {zlib.crc32(b'123456789'):#X}".replace("0X", "0x") in doc


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d[:10], "shorter than"),
        (lambda d: d[:-1], "truncated"),
        (lambda d: d + b"\0", "oversized"),
        (lambda d: b"XTDM" + d[4:], "bad magic"),
        (lambda d: recrc(d[:4] + b"\x02" + d[5:]), "unsupported protocol version 2"),
        (lambda d: recrc(d[:5] + b"\x09" + d[6:]), "unknown packet type 9"),
        (lambda d: recrc(d[:6] + struct.pack("<H", 100) + d[8:]), "payload of 100 bytes"),
        (lambda d: d[:-4] + bytes(4), "CRC mismatch"),
        (lambda d: d[:40] + bytes([d[40] ^ 1]) + d[41:], "CRC mismatch"),
        (lambda d: recrc(d[:32] + struct.pack("<d", float("nan")) + d[40:]), r"tensions\[0\]=nan is not"),
        (lambda d: recrc(d[:48] + struct.pack("<d", float("inf")) + d[56:]), r"tensions\[2\]=inf is not"),
        (lambda d: recrc(d[:24] + struct.pack("<I", 1 << 9) + d[28:]), "unknown flag bits"),
        (lambda d: recrc(d[:8] + bytes(4) + d[12:]), "session id 0"),
        # the documented order: reserved bytes, then finite floats, then flags
        (lambda d: recrc(d[:24] + struct.pack("<II", 1 << 9, 1) + d[32:]), "reserved bytes"),
        (
            lambda d: recrc(
                d[:24] + struct.pack("<I", 1 << 9) + d[28:32] + struct.pack("<d", float("nan")) + d[40:]
            ),
            "not finite",
        ),
    ],
)
def test_command_rejections(mutate, message):
    with pytest.raises(WireError, match=message):
        wire.decode(mutate(sample_command().encode()))


def test_feedback_rejects_non_finite_everywhere_and_names_the_field():
    good = sample_feedback().encode()
    first_float = wire.HEADER_SIZE + 24
    names = [(f, i) for f, n in (("tension", 15), ("motor_pos", 15), ("motor_vel", 15)) for i in range(n)]
    names += [(f, i) for f in ("joint_pos", "joint_vel") for i in range(7)]
    assert len(names) == 3 * 15 + 2 * 7
    for k, (field, i) in enumerate(names):
        for bad in (float("nan"), float("-inf")):
            off = first_float + 8 * k
            data = recrc(good[:off] + struct.pack("<d", bad) + good[off + 8 :])
            with pytest.raises(WireError, match=rf"^Feedback: {field}\[{i}\]={bad} is not finite$"):
                wire.decode(data)
    two = bytearray(good)
    struct.pack_into("<d", two, first_float + 8 * 3, float("nan"))
    struct.pack_into("<d", two, first_float + 8 * 46, float("inf"))
    with pytest.raises(WireError, match=r"tension\[3\]=nan, joint_pos\[1\]=inf are not finite"):
        wire.decode(recrc(bytes(two)))


def test_other_rejections():
    with pytest.raises(WireError, match="expected bytes"):
        wire.decode("LTDM")
    ack = wire.HelloAck(1, 2, 3, 1, 4, "hub").encode()
    off = wire.HEADER_SIZE + 16
    with pytest.raises(WireError, match="not ASCII"):
        wire.decode(recrc(ack[:off] + b"\xff" * 16 + ack[off + 16 :]))
    hello = wire.Hello(1, 2, 3).encode()
    off = wire.HEADER_SIZE + 8
    with pytest.raises(WireError, match="version_min 5 > version_max 1"):
        wire.decode(recrc(hello[:off] + b"\x05\x01" + hello[off + 2 :]))


@pytest.mark.parametrize(
    "kw, message",
    [
        ({"tensions": np.full(14, 3.0)}, r"shape \(15,\)"),
        ({"tensions": np.full((15, 1), 3.0)}, r"shape \(15,\)"),
        ({"tensions": [3.0] * 14 + [float("nan")]}, r"tensions\[14\]=nan is not finite"),
        ({"tensions": [3.0] * 14 + [float("inf")]}, "not finite"),
        ({"tensions": ["a"] * 15}, "not an array of numbers"),
        ({"seq": -1}, "does not fit in uint32"),
        ({"seq": 2**32}, "does not fit in uint32"),
        ({"seq": 1.0}, "must be an integer"),
        ({"session": True}, "must be an integer"),
        ({"session": 0}, "session ids are non-zero"),
        ({"host_time_ns": 2**64}, "uint64"),
        ({"flags": 1 << 8}, "unknown bits"),
    ],
)
def test_construction_validates(kw, message):
    with pytest.raises(WireError, match=message):
        sample_command(**kw)


def test_feedback_construction_validates():
    with pytest.raises(WireError, match="joint_pos"):
        sample_feedback(joint_pos=np.zeros(6))
    with pytest.raises(WireError, match="channel_faults"):
        sample_feedback(channel_faults=[0] * 14 + [70000])
    with pytest.raises(WireError, match="channel_faults"):
        sample_feedback(channel_faults=[0.5] * 15)
    with pytest.raises(WireError, match="ASCII"):
        wire.HelloAck(1, 2, 3, 1, 4, "hüb")
    with pytest.raises(WireError, match="at most 16"):
        wire.HelloAck(1, 2, 3, 1, 4, "x" * 17)
    with pytest.raises(WireError, match="not a wire packet"):
        wire.encode(object())


def test_input_arrays_are_copied():
    t = np.full(15, 3.0)
    cmd = sample_command(tensions=t)
    t[0] = 99.0
    assert cmd.tensions[0] == 3.0


def test_sequence_arithmetic_wraps():
    assert wire.seq_newer(1, 0) and not wire.seq_newer(0, 1) and not wire.seq_newer(5, 5)
    assert wire.seq_newer(0, 2**32 - 1)
    assert wire.seq_distance(0, 2**32 - 1) == 1
    assert wire.seq_distance(2**32 - 2, 1) == -3


def test_motor_length_conversion_round_trip():
    length = np.linspace(0.1, 0.4, 15)
    vel = np.linspace(-0.1, 0.1, 15)
    pos, mvel = wire.motor_from_length(length, vel)
    back, bvel = wire.length_from_motor(pos, mvel)
    np.testing.assert_allclose(back, length, atol=1e-12)
    np.testing.assert_allclose(bvel, vel, atol=1e-12)
    # reeling in (motor angle up) shortens the muscle
    assert wire.length_from_motor(pos + 1.0)[0][0] < length[0]


def test_flag_names():
    assert wire.flag_names(wire.STATUS_ESTOP | wire.STATUS_OVERTEMP | (1 << 20), wire.STATUS_NAMES) == [
        "estop",
        "overtemp",
        "bit20",
    ]


@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=700))
def test_random_bytes_only_wire_error(data):
    try:
        wire.decode(data)
    except WireError:
        pass


@settings(max_examples=500, deadline=None)
@given(packets, st.data())
def test_mutated_packets_never_pass_or_crash(packet, data):
    raw = bytearray(packet.encode())
    n = data.draw(st.integers(1, 8))
    for _ in range(n):
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i] ^= data.draw(st.integers(1, 255))
    if bytes(raw) == packet.encode():  # the flips cancelled out
        return
    fix_crc = data.draw(st.booleans())
    if fix_crc:
        raw = bytearray(recrc(bytes(raw)))
    try:
        back = wire.decode(bytes(raw))
    except WireError:
        return
    # Only a CRC-fixed mutation of a field may decode, and then it must be a valid, different packet.
    assert fix_crc
    assert back.encode() == bytes(raw)


def test_bulk_fuzz_hundred_thousand_datagrams():
    """10^5 random and mutated datagrams: only WireError, and nothing corrupted passes."""
    rng = random.Random(1234)
    templates = [
        sample_command().encode(),
        sample_feedback().encode(),
        wire.Hello(1, 2, 3).encode(),
        wire.HelloAck(1, 2, 3, 1, 4, "hub").encode(),
        wire.Heartbeat(1, 2, 3).encode(),
    ]
    passed = 0
    for k in range(100_000):
        mode = k % 4
        if mode == 0:
            data = rng.randbytes(rng.randrange(0, 600))
        elif mode == 1:  # valid header, random rest
            t = rng.choice(templates)
            data = t[:16] + rng.randbytes(len(t) - 16)
        else:  # bit flips in a valid packet (mode 3 also truncates/extends)
            data = bytearray(rng.choice(templates))
            for _ in range(rng.randrange(1, 4)):
                data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
            if mode == 3:
                cut = rng.randrange(len(data) + 8)
                data = bytes(data[:cut]) + rng.randbytes(max(0, cut - len(data)))
            data = bytes(data)
        if data in templates:  # the flips cancelled out: not a corrupted datagram
            continue
        try:
            wire.decode(data)
            passed += 1
        except WireError:
            pass
    # A corrupted datagram passes only if the corruption also matches the CRC: about 2^-32 each.
    assert passed == 0
