"""The reusable in-place messages of the node hot paths equal the messages of the plain builders.

Both providers (rclpy classes, rosbags dataclasses); compared field by field and as CDR bytes,
after many reuses of the same writer (a stale value would show up as a mismatch).
"""

import numpy as np
import pytest
from conftest import spin_until
from ltdm_msgs_py.errors import ConversionError, ParameterError
from ltdm_msgs_py.msgtypes import plain_types, ros_types

from ltdm_msgs_py import arm, convert, ros

PROVIDERS = ["plain", "ros"]


def _types(kind):
    if kind == "ros":
        pytest.importorskip("rclpy")
        return ros_types()
    return plain_types()


def _stamps(rng, n):
    # negative, zero, around a second boundary, large
    fixed = [0, -1, 999_999_999, 1_000_000_000, -1_500_000_001, 2**40 + 7]
    return fixed + [int(x) for x in rng.integers(-(2**50), 2**50, n)]


def _same(types, fast, slow, nan=False):
    assert types.serialize(fast) == types.serialize(slow)
    if types.kind == "ros" and not nan:  # NaN != NaN field-wise; the bytes above still compare
        assert fast == slow


@pytest.mark.parametrize("kind", PROVIDERS)
@pytest.mark.parametrize(
    ("names", "fields"), [(arm.JOINT_NAMES, 2), (arm.MUSCLE_NAMES, 3), (arm.JOINT_NAMES, 1)]
)
def test_joint_state_writer_equals_builder_over_many_fills(kind, names, fields):
    types = _types(kind)
    rng = np.random.default_rng(3)
    w = convert.JointStateWriter(names, fields, types=types)
    n = len(names)
    for i, ns in enumerate(_stamps(rng, 40)):
        blocks = [rng.normal(size=n) for _ in range(fields)]
        if i % 7 == 3:
            blocks[0][i % n] = np.nan  # measured data may hold NaN
        fast = w.fill(ns, *blocks)
        assert fast is w.msg
        slow = convert.joint_state_msg(ns, names, *blocks, types=types, ns=True)
        _same(types, fast, slow, nan=i % 7 == 3)
        t, *arrays = convert.joint_state_to_arrays(fast, names)
        assert t == convert.time_to_sec(slow.header.stamp)
        for got, want in zip(arrays[:fields], blocks, strict=True):
            np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("kind", PROVIDERS)
def test_float_array_writer_equals_builder_and_rejects_bad_commands_unchanged(kind):
    types = _types(kind)
    rng = np.random.default_rng(4)
    w = convert.tension_command_writer(types)
    last = None
    for _ in range(30):
        x = arm.MIN_TENSION + rng.uniform(0, 50, arm.N_MUSCLES)
        _same(types, w.fill(x), convert.tension_command_msg(x, types=types))
        np.testing.assert_array_equal(convert.msg_to_tension_command(w.msg), x)
        last = x
    _same(types, w.fill(list(last)), convert.tension_command_msg(last, types=types))  # a list works too
    for bad, why in (
        (np.r_[last[:3], np.nan, last[4:]], "value 3 is nan"),
        (np.r_[last[:14], np.inf], "value 14 is inf"),
        (last[:14], "expected 15 values, got 14"),
        (np.ones((15, 1)), "1-D"),
        (["a"] * 15, "not an array of numbers"),
    ):
        with pytest.raises(ConversionError, match=why):
            w.fill(bad)
        np.testing.assert_array_equal(convert.msg_to_tension_command(w.msg), last)  # untouched
    # huge but finite values are commands too (the exact check behind the fast one)
    big = np.full(arm.N_MUSCLES, 1e200)
    with np.errstate(over="ignore"):
        np.testing.assert_array_equal(convert.msg_to_tension_command(w.fill(big)), big)
    # non-finite allowed when asked (e.g. a measured array)
    free = convert.FloatArrayWriter("iteration", 6, finite=False, types=types)
    row = np.array([1.0, np.nan, 2.0, 3.0, np.inf, 5.0])
    want = convert.float_array_msg(row, "iteration", 6, finite=False, types=types)
    _same(types, free.fill(row), want, nan=True)


@pytest.mark.parametrize("kind", PROVIDERS)
def test_point_and_clock_writers_equal_builders(kind):
    types = _types(kind)
    rng = np.random.default_rng(5)
    wp, wc = convert.PointStampedWriter(types=types), convert.ClockWriter(types)
    for ns in _stamps(rng, 30):
        p = rng.normal(size=3)
        _same(types, wp.fill(ns, p), convert.point_stamped_msg(ns, p, types=types, ns=True))
        _same(types, wc.fill(ns), convert.clock_msg(ns, types, ns=True))
    _same(types, wp.fill(5, [1, 2, 3]), convert.point_stamped_msg(5, [1, 2, 3], types=types, ns=True))
    _same(
        types,
        wp.fill(5, np.array([np.nan, 0, 1])),
        convert.point_stamped_msg(5, [np.nan, 0, 1], types=types, ns=True),
        nan=True,
    )
    with pytest.raises(ConversionError, match="expected 3 values"):
        wp.fill(0, np.zeros(4))
    with pytest.raises(ConversionError, match="does not fit"):
        wc.fill(2**31 * 1_000_000_000)
    with pytest.raises(ConversionError, match="expected 2 arrays"):
        convert.JointStateWriter(arm.JOINT_NAMES, 2, types=types).fill(0, np.zeros(7))
    with pytest.raises(ConversionError, match="expected 7 values"):
        convert.JointStateWriter(arm.JOINT_NAMES, 1, types=types).fill(0, np.zeros(6))
    with pytest.raises(ConversionError, match="fields must be"):
        convert.JointStateWriter(arm.JOINT_NAMES, 4, types=types)


def test_reused_message_publishes_each_fill_over_dds(ros_context):
    """rclpy serialises at publish: every fill of the one object arrives with its own values."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    types = ros_types()
    node = __import__("rclpy").create_node("speed_paths_probe", context=ros_context)
    qos = QoSProfile(depth=100, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)
    got = []
    node.create_subscription(
        JointState, "speed_paths/js", lambda m: got.append(convert.msg_to_joints(m)), qos
    )
    pub = node.create_publisher(JointState, "speed_paths/js", qos)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    try:
        assert spin_until(ex, lambda: pub.get_subscription_count() > 0, 30)
        w = convert.JointStateWriter(arm.JOINT_NAMES, 2, types=types)
        for k in range(20):
            pub.publish(w.fill(k * 1_000_000, np.full(7, float(k)), np.full(7, -float(k))))
        assert spin_until(ex, lambda: len(got) >= 20, 30)
        for k, (t, q, qd, _tau) in enumerate(got):
            assert t == pytest.approx(k * 1e-3, abs=1e-12)
            np.testing.assert_array_equal(q, np.full(7, float(k)))
            np.testing.assert_array_equal(qd, np.full(7, -float(k)))
    finally:
        ex.shutdown()
        node.destroy_node()


def test_spin_node_rejects_an_unknown_executor_before_init(monkeypatch):
    monkeypatch.setenv("LTDM_EXECUTOR", "turbo")
    with pytest.raises(ParameterError, match="turbo"):
        ros.spin_node(lambda: None)
    with pytest.raises(ParameterError, match="bogus"):
        ros.make_executor("bogus")
