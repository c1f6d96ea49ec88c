"""MEASUREMENT, a period's whole state in one JointState: its writer, its builder, its decoders.

Compared as CDR bytes and value by value, with both providers (rclpy classes, rosbags
dataclasses), over many reuses of one writer (a stale value would show up as a mismatch).
"""

import numpy as np
import pytest
from conftest import PROVIDERS, types_of
from ltdm_msgs_py.errors import ConversionError
from ltdm_msgs_py.msgtypes import plain_types, ros_types

from ltdm_msgs_py import arm, convert, topics

NAMES = [*arm.JOINT_NAMES, *arm.MUSCLE_NAMES]


def _state(rng, hand=True):
    parts = [rng.normal(size=n) for n in (7, 7, 15, 15, 15)]
    return (*parts, rng.normal(size=3) if hand else None)


def _equal(got, want):
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        if w is None:
            assert g is None
        else:
            assert g.dtype == np.float64 and g.shape == w.shape
            np.testing.assert_array_equal(g, w)


def test_the_topic_and_the_names():
    assert topics.MEASUREMENT.type == "sensor_msgs/msg/JointState" and topics.MEASUREMENT.qos == topics.SENSOR
    assert list(convert.MEASUREMENT_NAMES) == NAMES
    assert list(convert.MEASUREMENT_NAMES_HAND) == [*NAMES, "hand_x", "hand_y", "hand_z"]


@pytest.mark.parametrize("hand", [True, False])
def test_the_writer_equals_the_builder_over_many_fills(hand):
    plain = plain_types()
    pytest.importorskip("rclpy")
    rt = ros_types()
    rng = np.random.default_rng(11)
    w = convert.MeasurementWriter(hand)
    for i, ns in enumerate([0, 999_999_999, 1_000_000_000, 2**40 + 7, *rng.integers(0, 2**50, 20)]):
        state = _state(rng, hand)
        if i % 4 == 1:
            state[2][3] = np.nan  # measured data may hold NaN
        data = w.fill(int(ns), *state)
        built = convert.measurement_msg(int(ns), *state, types=plain, ns=True)
        assert data == plain.serialize(built)  # rosbags: every byte
        msg = rt.deserialize(data, "sensor_msgs/msg/JointState")  # what a subscriber gets
        assert list(msg.name) == list(w.names)
        t, *parts = convert.msg_to_measurement(msg)
        assert t == int(ns) / 1_000_000_000 and convert.time_to_ns(msg.header.stamp) == int(ns)
        _equal(parts, list(state))
        # the entries nobody measures are NaN: the joints' torques, the hand's rates and forces
        assert np.isnan(np.asarray(msg.effort)[: arm.N_JOINTS]).all()
        assert np.isnan(np.asarray(msg.effort)[len(NAMES) :]).all()
        assert np.isnan(np.asarray(msg.velocity)[len(NAMES) :]).all()
        assert len(msg.position) == len(msg.velocity) == len(msg.effort) == len(w.names)


@pytest.mark.parametrize("kind", PROVIDERS)
def test_the_raw_decoder_equals_the_converter_on_both_layouts(kind):
    types = types_of(kind)
    rng = np.random.default_rng(12)
    dec = convert.RawDecoder.measurement(types)
    for hand in (True, False, True):
        for ns in (0, 5, 2**40 + 3):
            state = _state(rng, hand)
            msg = convert.measurement_msg(ns, *state, types=types, ns=True)
            hits = dec.fast_hits
            stamp, *got = dec.decode(types.serialize(msg) + b"\0\0\0\0")  # + rclpy's slack
            assert dec.fast_hits == hits + 1 and stamp == ns
            _equal(got, list(state))
            _equal(got, convert.msg_to_measurement(msg)[1:])
            arrays = [g for g in got if g is not None]
            assert all(a.flags.writeable for a in arrays)  # the caller's own copy
    assert dec.slow_hits == 0


@pytest.mark.parametrize("kind", PROVIDERS)
def test_other_layouts_decode_through_the_converter_and_bad_ones_say_why(kind):
    types = types_of(kind)
    ser = types.serialize
    dec = convert.RawDecoder.measurement(types)
    p = np.arange(22.0)
    # another frame and no velocity or effort: the converter's result, the rest NaN
    other = convert.joint_state_msg(7, NAMES, p, frame_id="elsewhere", types=types, ns=True)
    stamp, q, dq, length, velocity, tension, hand = dec.decode(ser(other))
    assert dec.slow_hits == 1 and stamp == 7 and hand is None
    np.testing.assert_array_equal(q, p[:7])
    np.testing.assert_array_equal(length, p[7:])
    assert np.isnan(dq).all() and np.isnan(velocity).all() and np.isnan(tension).all()

    def error(msg):
        with pytest.raises(ConversionError) as fast:
            dec.decode(ser(msg))
        with pytest.raises(ConversionError) as slow:
            convert.msg_to_measurement(msg)
        assert str(fast.value) == str(slow.value)
        return str(fast.value)

    # the separate topics' messages are no measurement
    joints = convert.joints_msg(7, np.zeros(7), np.zeros(7), types=types, ns=True)
    assert "7 names, expected 22 (the joints, then the muscles) or 25 (then hand_x, hand_y, hand_z)" in error(
        joints
    )
    swapped = convert.joint_state_msg(7, [*NAMES[1::-1], *NAMES[2:]], p, types=types, ns=True)
    assert f"name 0 is {NAMES[1]!r}, expected {NAMES[0]!r}" in error(swapped)
    short = convert.joint_state_msg(7, NAMES, p, np.zeros(22), types=types, ns=True)
    short.effort = types.float_seq(np.zeros(21))
    assert "JointState.effort: expected 22 values, got 21" in error(short)


def test_the_writer_refuses_wrong_sizes_and_a_hand_it_has_no_place_for():
    rng = np.random.default_rng(13)
    w = convert.MeasurementWriter(hand=True)
    good = _state(rng)
    before = w.fill(5, *good)
    for k, what in enumerate(("q", "dq", "muscle length", "muscle velocity", "tension", "hand")):
        bad = list(good)
        bad[k] = bad[k][:-1]
        n = len(good[k])
        with pytest.raises(ConversionError, match=f"measurement {what}: expected {n} values, got {n - 1}"):
            w.fill(5, *bad)
        with pytest.raises(ConversionError, match=f"measurement {what}"):
            convert.measurement_msg(5, *bad, ns=True)
    assert w.fill(5, *good) == before  # every fill writes every part: nothing stale
    with pytest.raises(ConversionError, match="a hand position"):
        w.fill(5, *good[:5])
    with pytest.raises(ConversionError, match="no hand entries"):
        convert.MeasurementWriter(hand=False).fill(5, *good)
    with pytest.raises(ConversionError, match="does not fit"):
        w.fill(2**31 * 1_000_000_000, *good)
    assert w.fill(5, *[list(x) for x in good]) == before  # lists work too
