"""The reusable in-place messages of the node hot paths equal the messages of the plain builders.

Both providers (rclpy classes, rosbags dataclasses); compared field by field and as CDR bytes,
after many reuses of the same writer (a stale value would show up as a mismatch).
"""

import numpy as np
import pytest
from conftest import PROVIDERS, spin_until, types_of
from ltdm_msgs_py.errors import ConversionError, ParameterError
from ltdm_msgs_py.msgtypes import plain_types, ros_types

from ltdm_msgs_py import arm, convert, ros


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
    types = types_of(kind)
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
    types = types_of(kind)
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
    types = types_of(kind)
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


@pytest.mark.parametrize("kind", ["events", "single"])
def test_spinner_runs_a_never_idle_loop_in_chunks_that_end_on_wake_and_check_period(ros_context, kind):
    """A ping-pong never runs out of work: the EventsExecutor's own time-out would never end a
    chunk. The Spinner's waker thread does (every check period), and wake() ends one at once."""
    import threading
    import time

    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray

    rclpy = __import__("rclpy")
    node = rclpy.create_node("spinner_probe", context=ros_context)
    qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
    pub = node.create_publisher(Float64MultiArray, "spinner/ping", qos)
    count = [0]

    def bounce(msg):
        count[0] += 1
        pub.publish(msg)

    node.create_subscription(Float64MultiArray, "spinner/ping", bounce, qos)
    ex = ros.make_executor(kind, context=ros_context)
    ex.add_node(node)
    try:
        with pytest.raises(ParameterError, match="check_period"):
            ros.Spinner(ex, check_period=0.0)
        with ros.Spinner(ex, check_period=0.05) as spinner:
            assert spinner.events == (kind == "events")
            deadline = time.monotonic() + 60
            while count[0] == 0:  # kick until the subscription matched and the loop runs
                assert time.monotonic() < deadline, "the ping-pong never started"
                pub.publish(Float64MultiArray(data=[1.0]))
                spinner.spin()
            chunks, n0 = 0, count[0]
            t_end = time.monotonic() + 1.0
            while time.monotonic() < t_end:  # each chunk returns: the waker (or spin_once) ends it
                spinner.spin()
                chunks += 1
            assert count[0] > n0 and chunks >= 2, (chunks, count[0] - n0)
            if kind == "events":
                assert count[0] - n0 > chunks  # many callbacks per chunk, not one per call
                woken = []
                with ros.Spinner(ex, check_period=600.0) as slow:  # only wake() can end a chunk
                    threading.Timer(0.2, lambda: (woken.append(count[0]), slow.wake())).start()
                    slow.spin()
                    assert woken and count[0] >= woken[0]
        assert spinner._thread is None  # the waker ends with the block
    finally:
        ex.shutdown()
        node.destroy_node()


# ----------------------------------------------------------------------------- serialized hot paths
# The nodes publish CdrWriter bytes and take raw bytes through RawDecoder: same messages on the
# topics, no rclpy message objects. These pin both to the builders and converters above.


def _cdr_writer_cases():
    """(writer, builder(stamp, *blocks) -> message, block sizes, finite)."""
    js = convert.joint_state_msg
    return [
        (
            convert.CdrWriter.joint_state(arm.JOINT_NAMES, 2),
            lambda ns, *b, types: js(ns, arm.JOINT_NAMES, *b, types=types, ns=True),
            (7, 7),
        ),
        (
            convert.CdrWriter.joint_state(arm.MUSCLE_NAMES, 3),
            lambda ns, *b, types: js(ns, arm.MUSCLE_NAMES, *b, types=types, ns=True),
            (15, 15, 15),
        ),
        (
            convert.CdrWriter.joint_state(arm.MUSCLE_NAMES, 1),
            lambda ns, *b, types: js(ns, arm.MUSCLE_NAMES, *b, types=types, ns=True),
            (15,),
        ),
        (  # effort only: the applied tensions (TENSION_APPLIED)
            convert.CdrWriter.joint_state(arm.MUSCLE_NAMES, ("effort",)),
            lambda ns, e, types: js(ns, arm.MUSCLE_NAMES, None, None, e, types=types, ns=True),
            (15,),
        ),
        (
            convert.CdrWriter.point_stamped(),
            lambda ns, p, types: convert.point_stamped_msg(ns, p, types=types, ns=True),
            (3,),
        ),
        (convert.CdrWriter.clock(), lambda ns, types: convert.clock_msg(ns, types, ns=True), ()),
    ]


def _non_padding_equal(layout, got: bytes, want: bytes):
    """Bytes equal except at CDR alignment padding (Fast-CDR leaves it uninitialised) and slack."""
    a = np.frombuffer(got, np.uint8)[: layout.size].copy()
    b = np.frombuffer(want, np.uint8)[: layout.size].copy()
    a[layout.padding] = 0
    b[layout.padding] = 0
    assert len(got) == layout.size and len(want) >= layout.size
    np.testing.assert_array_equal(a, b)


def test_cdr_writers_equal_the_builders_over_many_fills():
    pytest.importorskip("rclpy")
    plain, rt = plain_types(), ros_types()
    rng = np.random.default_rng(6)
    for w, build, sizes in _cdr_writer_cases():
        for i, ns in enumerate(_stamps(rng, 30)):
            blocks = [rng.normal(size=n) for n in sizes]
            if i % 5 == 2 and blocks:
                blocks[0][0] = np.nan  # measured data may hold NaN
            data = w.fill(ns, *blocks)
            assert isinstance(data, bytes)
            assert data == plain.serialize(build(ns, *blocks, types=plain))  # rosbags: every byte
            slow = build(ns, *blocks, types=rt)
            _non_padding_equal(w.layout, data, rt.serialize(slow))
            if i % 5 != 2:
                assert rt.deserialize(data, w.layout.typename) == slow
    cmd = convert.CdrWriter.tension_command()
    for _ in range(20):
        x = arm.MIN_TENSION + rng.uniform(0, 50, arm.N_MUSCLES)
        data = cmd.fill(x)
        assert data == plain.serialize(convert.tension_command_msg(x, types=plain))
        assert rt.deserialize(data, "std_msgs/msg/Float64MultiArray") == convert.tension_command_msg(
            x, types=rt
        )
    assert cmd.fill(list(x)) == cmd.fill(x)  # a list works too
    it = convert.CdrWriter.float_array("iteration", 6, finite=False)
    row = np.array([1.0, np.nan, 2.0, 3.0, np.inf, 5.0])
    assert it.fill(row) == plain.serialize(
        convert.float_array_msg(row, "iteration", 6, finite=False, types=plain)
    )


def test_cdr_writers_reject_what_the_message_writers_reject():
    cmd = convert.CdrWriter.tension_command()
    good = arm.MIN_TENSION + 1.0
    before = cmd.fill(good)
    slow = convert.tension_command_writer()
    for bad in (
        np.r_[good[:3], np.nan, good[4:]],
        np.r_[good[:14], np.inf],
        good[:14],
        np.ones((15, 1)),
        ["a"] * 15,
    ):
        with pytest.raises(ConversionError) as fast_err:
            cmd.fill(bad)
        with pytest.raises(ConversionError) as slow_err:
            slow.fill(bad)
        assert str(fast_err.value) == str(slow_err.value)
        assert bytes(cmd._buf) == before  # untouched
    ms = convert.CdrWriter.joint_state(arm.MUSCLE_NAMES, 3)
    z = np.zeros(15)
    before = ms.fill(7, z + 1, z + 2, z + 3)
    with pytest.raises(ConversionError, match=r"JointState.effort: expected 15 values, got 14"):
        ms.fill(8, z, z, z[:14])
    with pytest.raises(ConversionError, match="expected 3 arrays, got 2"):
        ms.fill(8, z, z)
    with pytest.raises(ConversionError, match="does not fit"):
        ms.fill(2**31 * 1_000_000_000, z, z, z)
    assert ms.fill(7, z + 1, z + 2, z + 3) == before  # every fill writes everything: nothing stale
    with pytest.raises(ConversionError, match="PointStamped: expected 3 values, got 4"):
        convert.CdrWriter.point_stamped().fill(0, np.zeros(4))
    with pytest.raises(ConversionError, match="fields must be"):
        convert.CdrWriter.joint_state(arm.JOINT_NAMES, 4)
    for bad in ((), ("effort", "effort"), ("torque",), ("effort", "position")):
        with pytest.raises(ConversionError, match="fields must name"):
            convert.CdrWriter.joint_state(arm.JOINT_NAMES, bad)


def _garbled_padding(layout, data: bytes, rng) -> bytes:
    buf = bytearray(data)
    for i in layout.padding.tolist():
        buf[i] = int(rng.integers(0, 256))
    return bytes(buf)


@pytest.mark.parametrize("kind", PROVIDERS)
def test_raw_decoders_equal_the_converters(kind):
    types = types_of(kind)
    rng = np.random.default_rng(7)
    cases = [
        (convert.RawDecoder.joints(types), convert.msg_to_joints, arm.JOINT_NAMES, (2, 3, 1)),
        (convert.RawDecoder.muscles(types), convert.msg_to_muscles, arm.MUSCLE_NAMES, (3, 2, 1)),
    ]
    for dec, conv, names, field_counts in cases:
        n = len(names)
        for fields in field_counts:
            for ns in _stamps(rng, 10):
                blocks = [rng.normal(size=n) for _ in range(fields)]
                blocks[0][1] = np.nan
                msg = convert.joint_state_msg(ns, names, *blocks, types=types, ns=True)
                layout = convert.FixedLayout.joint_state(names, fields=fields)
                data = _garbled_padding(layout, types.serialize(msg) + b"\0\0\0\0", rng)  # + slack
                hits = dec.fast_hits
                got = dec.decode(data)
                assert dec.fast_hits == hits + 1  # the fast path, not the fall-back
                t, *want = conv(msg)
                assert got[0] == convert.time_to_ns(msg.header.stamp)
                assert len(got) == 4
                for k, (g, w) in enumerate(zip(got[1:], want, strict=True)):
                    assert g.dtype == np.float64 and g.shape == (n,)
                    assert g.flags.writeable == (k < fields)  # absent fields: one shared NaN array
                    np.testing.assert_array_equal(g, w)
                present = got[1 : 1 + fields]
                for a in range(fields):  # one copy of the floats, blocks that do not overlap
                    for b in range(a + 1, fields):
                        assert not np.shares_memory(present[a], present[b])
    ee = convert.RawDecoder.point_stamped(types)
    for ns in _stamps(rng, 10):
        p = rng.normal(size=3)
        msg = convert.point_stamped_msg(ns, p, types=types, ns=True)
        stamp, got = ee.decode(types.serialize(msg))
        assert stamp == ns
        np.testing.assert_array_equal(got, convert.point_stamped_to_numpy(msg)[1])
    cmd = convert.RawDecoder.tension_command(types)
    for _ in range(10):
        x = arm.MIN_TENSION + rng.uniform(0, 50, arm.N_MUSCLES)
        np.testing.assert_array_equal(
            cmd.decode(types.serialize(convert.tension_command_msg(x, types=types))), x
        )
    assert ee.slow_hits == 0 and cmd.slow_hits == 0


def _error(fn, *args):
    with pytest.raises(ConversionError) as err:
        fn(*args)
    return str(err.value)


@pytest.mark.parametrize("kind", PROVIDERS)
def test_raw_decoders_fall_back_to_the_converters_on_other_layouts(kind):
    """Other names, frames, sizes or NaN commands: the full converter's result, or its error."""
    types = types_of(kind)
    ser = types.serialize
    joints = convert.RawDecoder.joints(types)
    q = np.arange(7.0)
    other_frame = convert.joints_msg(5, q, q, frame_id="elsewhere", types=types, ns=True)
    got = joints.decode(ser(other_frame))
    assert joints.slow_hits == 1 and got[0] == 5
    np.testing.assert_array_equal(got[1], q)
    assert np.isnan(got[3]).all()
    # with rclpy's alignment slack (Fast-CDR pads to 8 bytes), as the topics deliver it
    for slack in (4, 8, 15):
        got = joints.decode(ser(other_frame) + bytes(range(slack)))
        np.testing.assert_array_equal(got[1], q)
    if kind == "plain":  # more than slack is not this message (rclpy ignores what follows)
        with pytest.raises(ConversionError, match="cannot decode"):
            joints.decode(ser(other_frame) + bytes(64))
    wrong = convert.joint_state_msg(5, [*arm.JOINT_NAMES[:6], "elbow_x"], q, types=types, ns=True)
    assert _error(joints.decode, ser(wrong)) == _error(convert.msg_to_joints, wrong)
    too_few = convert.joint_state_msg(5, arm.JOINT_NAMES[:6], q[:6], types=types, ns=True)
    assert _error(joints.decode, ser(too_few)) == _error(convert.msg_to_joints, too_few)
    muscles = convert.RawDecoder.muscles(types)
    wrong = convert.joint_state_msg(5, arm.JOINT_NAMES, q, types=types, ns=True)
    assert _error(muscles.decode, ser(wrong)) == _error(convert.msg_to_muscles, wrong)
    cmd = convert.RawDecoder.tension_command(types)
    good = arm.MIN_TENSION + 1.0
    bad = np.r_[good[:3], np.nan, good[4:]]
    nan = convert.float_array_msg(bad, "muscles", 15, finite=False, types=types)
    assert "value 3 is nan" in _error(cmd.decode, ser(nan))
    assert _error(cmd.decode, ser(nan)) == _error(convert.msg_to_tension_command, nan)
    for other in (
        convert.float_array_msg(good[:14], "muscles", 14, types=types),
        convert.float_array_msg(good, "activation", 15, types=types),
    ):
        assert _error(cmd.decode, ser(other)) == _error(convert.msg_to_tension_command, other)
    with pytest.raises(ConversionError, match="cannot decode"):
        cmd.decode(b"\x00\x01\x00\x00\x07")
    ee = convert.RawDecoder.point_stamped(types)
    msg = convert.point_stamped_msg(0.5, [1, 2, 3], frame_id="camera", types=types)
    stamp, p = ee.decode(ser(msg))
    assert ee.slow_hits == 1 and stamp == 500_000_000
    np.testing.assert_array_equal(p, [1, 2, 3])


def test_bytes_published_and_taken_raw_over_dds(ros_context):
    """CdrWriter bytes arrive at a typed subscriber as the builder's message; a raw
    subscriber decodes a typed publisher's message (with Fast-CDR's padding and slack)."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    types = ros_types()
    node = __import__("rclpy").create_node("speed_paths_raw", context=ros_context)
    qos = QoSProfile(depth=100, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)
    typed, raw = [], []
    dec = convert.RawDecoder.joints(types)
    node.create_subscription(JointState, "speed_paths/raw_out", typed.append, qos)
    node.create_subscription(
        JointState, "speed_paths/raw_in", lambda b: raw.append(dec.decode(b)), qos, raw=True
    )
    pub_bytes = node.create_publisher(JointState, "speed_paths/raw_out", qos)
    pub_typed = node.create_publisher(JointState, "speed_paths/raw_in", qos)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    try:
        assert spin_until(
            ex, lambda: pub_bytes.get_subscription_count() > 0 and pub_typed.get_subscription_count() > 0, 30
        )
        w = convert.CdrWriter.joint_state(arm.JOINT_NAMES, 2)
        for k in range(20):
            q = np.full(7, float(k))
            pub_bytes.publish(w.fill(k * 1_000_000, q, -q))
            pub_typed.publish(convert.joints_msg(k * 1_000_000, q, -q, types=types, ns=True))
        assert spin_until(ex, lambda: len(typed) >= 20 and len(raw) >= 20, 30)
        for k in range(20):
            q = np.full(7, float(k))
            assert typed[k] == convert.joints_msg(k * 1_000_000, q, -q, types=types, ns=True)
            stamp, got_q, got_qd, tau = raw[k]
            assert stamp == k * 1_000_000
            np.testing.assert_array_equal(got_q, q)
            np.testing.assert_array_equal(got_qd, -q)
            assert np.isnan(tau).all()
        assert dec.fast_hits == 20 and dec.slow_hits == 0
    finally:
        ex.shutdown()
        node.destroy_node()
