"""Every packet's byte layout as docs/wire_format.md gives it, not only COMMAND's.

Round trips cannot see a change made alike to the encoder and the decoder (two FEEDBACK
fields swapped, a field moved), after which a hub written from the spec would disagree with
the driver. Each field gets a distinct value and is read back with ``struct`` at its
documented offset, and a datagram built by hand from the spec is decoded.
"""

import struct
import zlib

import numpy as np

from ltdm_msgs_py import wire

P = 16  # payload offset


def _fb():
    return wire.Feedback(
        0x11223344, 0x55667788, 0x0A0B0C0D, 0x21, 0x0102030405060708, 0x1234, 0x77,
        np.arange(15.0) + 2.0, np.arange(15.0) * 0.1, -np.arange(15.0) * 0.01,
        np.arange(7.0) * 0.05, -np.arange(7.0) * 0.02, list(range(1, 16)),
    )  # fmt: skip


def test_feedback_fields_are_at_the_documented_offsets():
    fb = _fb()
    d = fb.encode()
    assert len(d) == 548 and d[:4] == b"LTDM" and d[5] == wire.FEEDBACK
    assert struct.unpack_from("<H", d, 6)[0] == 528
    assert struct.unpack_from("<II", d, 8) == (0x11223344, 0x55667788)
    assert struct.unpack_from("<I", d, P + 0)[0] == 0x0A0B0C0D  # command_seq
    assert struct.unpack_from("<I", d, P + 4)[0] == 0x21  # status
    assert struct.unpack_from("<Q", d, P + 8)[0] == 0x0102030405060708  # hub_time_ns
    assert struct.unpack_from("<I", d, P + 16)[0] == 0x1234  # commands_received
    assert struct.unpack_from("<I", d, P + 20)[0] == 0x77  # rx_errors
    assert struct.unpack_from("<15d", d, P + 24) == tuple(fb.tension)
    assert struct.unpack_from("<15d", d, P + 144) == tuple(fb.motor_pos)
    assert struct.unpack_from("<15d", d, P + 264) == tuple(fb.motor_vel)
    assert struct.unpack_from("<7d", d, P + 384) == tuple(fb.joint_pos)
    assert struct.unpack_from("<7d", d, P + 440) == tuple(fb.joint_vel)
    assert struct.unpack_from("<15H", d, P + 496) == tuple(range(1, 16))
    assert d[P + 526 : P + 528] == b"\0\0"
    assert struct.unpack_from("<I", d, 544)[0] == zlib.crc32(d[:544])


def test_a_feedback_built_by_hand_from_the_spec_decodes():
    body = struct.pack("<4sBBHII", b"LTDM", 1, 5, 528, 0x11223344, 0x55667788)
    body += struct.pack("<IIQII", 0x0A0B0C0D, 0x21, 0x0102030405060708, 0x1234, 0x77)
    body += struct.pack("<15d", *(np.arange(15.0) + 2.0))
    body += struct.pack("<15d", *(np.arange(15.0) * 0.1))
    body += struct.pack("<15d", *(-np.arange(15.0) * 0.01))
    body += struct.pack("<7d", *(np.arange(7.0) * 0.05))
    body += struct.pack("<7d", *(-np.arange(7.0) * 0.02))
    body += struct.pack("<15H", *range(1, 16)) + b"\0\0"
    assert wire.decode(body + struct.pack("<I", zlib.crc32(body))) == _fb()


def test_small_packets_are_at_the_documented_offsets():
    h = wire.Hello(0x01020304, 9, 0x1122334455667788, 1, 1).encode()
    assert len(h) == 36 and h[5] == wire.HELLO
    assert struct.unpack_from("<QBB", h, P) == (0x1122334455667788, 1, 1) and h[P + 10 : P + 16] == bytes(6)

    a = wire.HelloAck(0x0A0B0C0D, 3, 0x99, 1, 0x01020304, "hub-7", 0xCAFE, 15, 7, rate_hz=1000).encode()
    assert len(a) == 68 and a[5] == wire.HELLO_ACK
    assert struct.unpack_from("<QII", a, P) == (0x99, 1, 0x01020304)  # hub_time_ns, version, echo_session
    assert a[P + 16 : P + 32] == b"hub-7".ljust(16, b"\0")
    assert struct.unpack_from("<IBBH", a, P + 32) == (0xCAFE, 15, 7, 1000)
    assert a[P + 40 : P + 48] == bytes(8)

    b = wire.Heartbeat(0x01020304, 5, 0x42, 0x21, 0x77).encode()
    assert len(b) == 36 and b[5] == wire.HEARTBEAT
    assert struct.unpack_from("<QII", b, P) == (0x42, 0x21, 0x77)  # time_ns, status, echo_seq
