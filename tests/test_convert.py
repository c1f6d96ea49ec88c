"""Conversions between numpy and the LTDM messages, on both type providers, through real CDR."""

import importlib.util

import numpy as np
import pytest
from conftest import PROVIDERS, types_of
from ltdm_msgs_py.errors import ConversionError, ParameterError
from ltdm_msgs_py.msgtypes import plain_types, provider_of, ros_types
from ltdm_msgs_py.params import Param, ParamSet

from ltdm_msgs_py import arm, convert

RNG = np.random.default_rng(7)


def _both_cdr(build):
    """CDR of the same content built with each provider: (plain bytes, rclpy bytes)."""
    return plain_types().serialize(build(plain_types())), ros_types().serialize(build(ros_types()))


def _equal_but_padding(layout, ros_bytes, exact):
    """rclpy bytes equal ``exact`` except CDR padding (uninitialised by Fast-CDR) and trailing slack."""
    assert len(ros_bytes) >= len(exact)
    a = np.frombuffer(ros_bytes[: len(exact)], np.uint8).copy()
    a[layout.padding] = 0
    return a.tobytes() == exact


# ---------------------------------------------------------------- time


@pytest.mark.parametrize("kind", PROVIDERS)
def test_time_round_trips_and_negative_times_follow_ros(kind):
    types = types_of(kind)
    for ns in (0, 1, 999_999_999, 1_000_000_000, 123_456_789_012, -1, -1_700_000_000):
        msg = convert.time_msg(ns, types, ns=True)
        assert 0 <= msg.nanosec < 1_000_000_000
        assert convert.time_to_ns(msg) == ns
    m = convert.time_msg(-1.7, types)
    assert (m.sec, m.nanosec) == (-2, 300_000_000)
    assert convert.time_to_sec(convert.time_msg(12.345, types)) == pytest.approx(12.345, abs=1e-9)
    clk = convert.clock_msg(3.25, types)
    assert convert.clock_to_sec(types.deserialize(types.serialize(clk), "rosgraph_msgs/msg/Clock")) == 3.25
    with pytest.raises(ConversionError, match="not finite"):
        convert.time_msg(float("nan"), types)
    with pytest.raises(ConversionError, match="does not fit"):
        convert.time_msg(2**31 * 10**9, types, ns=True)


# ---------------------------------------------------------------- JointState / arrays


@pytest.mark.parametrize("kind", PROVIDERS)
def test_muscle_state_round_trip_through_cdr(kind):
    types = types_of(kind)
    x = RNG.normal(size=(3, arm.N_MUSCLES))
    x[1, 4] = np.nan  # measured data may hold NaN (sensor dropout)
    msg = convert.muscles_msg(7.001, *x, types=types)
    back = types.deserialize(types.serialize(msg), "sensor_msgs/msg/JointState")
    assert provider_of(back) is types
    t, length, vel, tension = convert.msg_to_muscles(back)
    assert t == pytest.approx(7.001, abs=1e-9)
    np.testing.assert_array_equal(length, x[0])
    np.testing.assert_array_equal(vel, x[1])
    np.testing.assert_array_equal(tension, x[2])


@pytest.mark.parametrize("kind", PROVIDERS)
def test_joint_state_names_and_lengths_are_checked(kind):
    types = types_of(kind)
    q = np.linspace(0, 0.3, arm.N_JOINTS)
    msg = convert.joints_msg(0.0, q, types=types)
    _, q2, dq, tau = convert.msg_to_joints(msg)
    np.testing.assert_array_equal(q2, q)
    assert np.isnan(dq).all() and np.isnan(tau).all()  # empty fields decode to NaN
    names = list(arm.JOINT_NAMES)
    names[3] = "elbow"
    bad = convert.joint_state_msg(0.0, names, q, types=types)
    with pytest.raises(ConversionError, match=r"name 3 is 'elbow', expected 'elbow_flexion'"):
        convert.msg_to_joints(bad)
    with pytest.raises(ConversionError, match="expected 7 names"):
        convert.msg_to_joints(convert.muscles_msg(0.0, np.zeros(15), types=types))
    with pytest.raises(ConversionError, match="expected 7 values, got 6"):
        convert.joints_msg(0.0, q[:6], types=types)
    short = convert.joints_msg(0.0, q, types=types)
    short.velocity = types.float_seq(np.zeros(3))
    with pytest.raises(ConversionError, match="velocity: expected 7 values, got 3"):
        convert.msg_to_joints(short)


@pytest.mark.parametrize("kind", PROVIDERS)
@pytest.mark.parametrize("n", [14, 16])
def test_wrong_sized_command_is_rejected_both_ways(kind, n):
    types = types_of(kind)
    with pytest.raises(ConversionError, match=f"expected 15 values, got {n}"):
        convert.tension_command_msg(np.ones(n), types=types)
    # A foreign publisher's wrong-sized (but self-consistent) message is refused on decode.
    msg = convert.float_array_msg(np.ones(n), "muscles", None, types=types)
    back = types.deserialize(types.serialize(msg), "std_msgs/msg/Float64MultiArray")
    with pytest.raises(ConversionError, match=f"expected 15 values, got {n}"):
        convert.msg_to_tension_command(back)


@pytest.mark.parametrize("kind", PROVIDERS)
def test_command_layout_label_and_nan_checked(kind):
    types = types_of(kind)
    f = np.linspace(2, 100, 15)
    msg = types.deserialize(
        types.serialize(convert.tension_command_msg(f, types=types)), "std_msgs/msg/Float64MultiArray"
    )
    np.testing.assert_array_equal(convert.msg_to_tension_command(msg), f)
    assert (
        msg.layout.dim[0].label == "muscles"
        and msg.layout.dim[0].size == 15
        and msg.layout.dim[0].stride == 15
    )
    with pytest.raises(ConversionError, match="label is 'joints'"):
        convert.msg_to_tension_command(convert.float_array_msg(f, "joints", types=types))
    nan = f.copy()
    nan[5] = np.nan
    with pytest.raises(ConversionError, match="value 5 is nan"):
        convert.tension_command_msg(nan, types=types)
    with pytest.raises(ConversionError, match="value 5 is nan"):
        convert.msg_to_tension_command(convert.float_array_msg(nan, finite=False, types=types))
    lying = convert.tension_command_msg(f, types=types)
    lying.layout.dim[0].size = 14
    with pytest.raises(ConversionError, match="layout size 14 but 15 values"):
        convert.msg_to_tension_command(lying)
    with pytest.raises(ConversionError, match="1-D array"):
        convert.tension_command_msg(np.ones((3, 5)), types=types)


@pytest.mark.parametrize("kind", PROVIDERS)
def test_point_and_diagnostics(kind):
    types = types_of(kind)
    p = np.array([0.1, -0.2, -0.9])
    msg = types.deserialize(
        types.serialize(convert.point_stamped_msg(1.5, p, types=types)), "geometry_msgs/msg/PointStamped"
    )
    t, p2 = convert.point_stamped_to_numpy(msg)
    assert t == 1.5 and msg.header.frame_id == "ltdm_base"
    np.testing.assert_array_equal(p2, p)
    desc = [
        {"name": "hub", "level": "WARN", "message": "late", "hardware_id": "h1", "values": {"rtt_ms": 1.5}},
        {"name": "muscle 3", "level": 2, "message": "slack"},
    ]
    d = convert.diagnostic_array_msg(2.0, desc, types=types)
    back = convert.diagnostic_array_to_dicts(
        types.deserialize(types.serialize(d), "diagnostic_msgs/msg/DiagnosticArray")
    )
    assert back[0] == {
        "name": "hub",
        "level": "WARN",
        "message": "late",
        "hardware_id": "h1",
        "values": {"rtt_ms": "1.5"},
    }
    assert back[1]["level"] == "ERROR" and back[1]["values"] == {}
    with pytest.raises(ConversionError, match="unknown level 'BAD'"):
        convert.diagnostic_array_msg(0.0, [{"name": "x", "level": "BAD"}], types=types)
    with pytest.raises(ConversionError, match="unknown keys"):
        convert.diagnostic_array_msg(0.0, {"x": {"lvl": 0}}, types=types)


# ---------------------------------------------------------------- both sides give the same CDR


def test_both_providers_give_identical_cdr():
    pytest.importorskip("rclpy")
    x = RNG.normal(size=(3, 15))
    cases = [
        (
            lambda T: convert.muscles_msg(123_456_789_012, *x, types=T, ns=True),
            convert.FixedLayout.joint_state(arm.MUSCLE_NAMES),
        ),
        (
            lambda T: convert.joints_msg(1.25, x[0, :7], x[1, :7], x[2, :7], types=T),
            convert.FixedLayout.joint_state(arm.JOINT_NAMES),
        ),
        (lambda T: convert.tension_command_msg(x[0] ** 2, types=T), None),
        (lambda T: convert.clock_msg(5.5, T), None),
        (lambda T: convert.string_msg("running 3", T), None),
        (lambda T: convert.point_stamped_msg(2.0, x[0, :3], types=T), convert.FixedLayout.point_stamped()),
        (
            lambda T: convert.diagnostic_array_msg(
                1.0, [{"name": "a", "level": 1, "values": {"k": "v"}}], types=T
            ),
            0,
        ),
    ]
    for build, layout in cases:
        plain, ros = _both_cdr(build)
        if layout is None:
            # No padding in these layouts; rclpy may append slack after the message end.
            assert ros[: len(plain)] == plain
        elif layout == 0:
            # Variable layout with padding: compare decoded content across providers instead.
            assert plain_types().deserialize(
                ros, "diagnostic_msgs/msg/DiagnosticArray"
            ) == plain_types().deserialize(plain, "diagnostic_msgs/msg/DiagnosticArray")
        else:
            assert _equal_but_padding(layout, ros, plain)
        # Each side reads the other's bytes.
        typename = build(plain_types()).__msgtype__
        assert plain_types().serialize(plain_types().deserialize(ros, typename)) == plain
        assert ros_types().deserialize(plain, typename) == build(ros_types())


def test_fixed_layouts_are_byte_identical_to_both_serializers():
    pytest.importorskip("rclpy")
    x = RNG.normal(size=(3, 15))
    t = 61_000_000_001
    cases = [
        (
            convert.FixedLayout.joint_state(arm.MUSCLE_NAMES),
            (t, *x),
            lambda T: convert.muscles_msg(t, *x, types=T, ns=True),
        ),
        (
            convert.FixedLayout.joint_state(arm.JOINT_NAMES),
            (t, *x[:, :7]),
            lambda T: convert.joints_msg(t, *x[:, :7], types=T, ns=True),
        ),
        (
            convert.FixedLayout.joint_state(arm.MUSCLE_NAMES, fields=1),
            (t, x[0]),
            lambda T: convert.muscles_msg(t, x[0], types=T, ns=True),
        ),
        (
            convert.FixedLayout.float_array("muscles", 15),
            (0, x[1]),
            lambda T: convert.tension_command_msg(x[1], types=T),
        ),
        (
            convert.FixedLayout.point_stamped(),
            (t, x[2, :3]),
            lambda T: convert.point_stamped_msg(t, x[2, :3], types=T, ns=True),
        ),
    ]
    for layout, args, build in cases:
        fast = layout.encode(*args)
        plain, ros = _both_cdr(build)
        assert fast == plain, layout.typename
        assert _equal_but_padding(layout, ros, fast), layout.typename
        stamps, blocks = layout.decode(np.frombuffer(fast, np.uint8)[None, :])
        if layout.stamp_offset is not None:
            assert stamps[0] == args[0]
        for got, want in zip(blocks, args[1:], strict=True):
            np.testing.assert_array_equal(got[0], want)


def test_fixed_layout_batch_decode_rejects_other_layouts():
    layout = convert.FixedLayout.joint_state(arm.MUSCLE_NAMES)
    x = RNG.normal(size=(50, 3, 15))
    rows = np.stack([np.frombuffer(layout.encode(i * 1_000_000, *x[i]), np.uint8) for i in range(50)])
    stamps, (pos, vel, eff) = layout.decode(rows)
    np.testing.assert_array_equal(stamps, np.arange(50) * 1_000_000)
    np.testing.assert_array_equal(pos, x[:, 0])
    np.testing.assert_array_equal(eff, x[:, 2])
    names = list(arm.MUSCLE_NAMES)
    names[0] = "shoulder_flexer"  # same length, other bytes
    other = np.frombuffer(convert.FixedLayout.joint_state(names).encode(0, *x[0]), np.uint8)
    rows[17] = other
    with pytest.raises(ConversionError, match="message 17 is not a sensor_msgs/msg/JointState"):
        layout.decode(rows)


# ---------------------------------------------------------------- ros.py


def test_qos_profile_matches_spec():
    pytest.importorskip("rclpy")
    from ltdm_msgs_py.ros import qos_profile
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    from ltdm_msgs_py import topics

    q = qos_profile(topics.SENSOR)
    assert q.reliability == ReliabilityPolicy.BEST_EFFORT and q.depth == 1
    q = qos_profile(topics.LATCHED)
    assert q.reliability == ReliabilityPolicy.RELIABLE and q.durability == DurabilityPolicy.TRANSIENT_LOCAL


PSET = ParamSet(
    (
        Param("gain", "double", 1.0, "learning gain (1)", min=0.0, max=2.0),
        Param("iterations", "int", 10, "number of trials", min=1),
        Param("mode", "string", "ddilc", "controller", choices=("ddilc", "cmc", "pid")),
        Param("period", "double", 0.001, "control period (s)", read_only=True),
        Param("weights", "double_array", [1.0, 1.0, 1.0], "weights", min=0.0, length=3),
        Param("tags", "string_array", [], "free tags"),
    )
)


@pytest.mark.ros
def test_declare_params_on_a_real_node(ros_context):
    import rclpy
    from ltdm_msgs_py.ros import declare_params
    from rclpy.parameter import Parameter

    changes = []
    node = rclpy.create_node("convert_params_test", context=ros_context)
    try:
        values = declare_params(node, PSET, on_change=changes.append)
        assert values == PSET.defaults()
        d = node.describe_parameter("gain")
        assert d.description == "learning gain (1)"
        assert (d.floating_point_range[0].from_value, d.floating_point_range[0].to_value) == (0.0, 2.0)
        assert node.describe_parameter("iterations").integer_range[0].from_value == 1
        assert "ddilc, cmc, pid" in node.describe_parameter("mode").additional_constraints
        assert "exactly 3 values" in node.describe_parameter("weights").additional_constraints
        assert node.describe_parameter("period").read_only

        r = node.set_parameters([Parameter("mode", value="bogus")])[0]
        assert not r.successful and "'bogus' is not one of ddilc, cmc, pid" in r.reason
        r = node.set_parameters([Parameter("weights", value=[1.0, 2.0])])[0]
        assert not r.successful and "expected 3 values, got 2" in r.reason
        r = node.set_parameters([Parameter("gain", value=5.0)])[0]
        assert not r.successful
        r = node.set_parameters([Parameter("period", value=0.002)])[0]
        assert not r.successful and "read-only" in r.reason
        assert node.get_parameter("period").value == 0.001 and node.get_parameter("mode").value == "ddilc"
        assert changes == []

        r = node.set_parameters([Parameter("mode", value="cmc")])[0]
        assert r.successful
        assert node.get_parameter("mode").value == "cmc"
        assert changes == [{"mode": "cmc"}]
    finally:
        node.destroy_node()


@pytest.mark.ros
def test_declare_params_rejects_bad_override(ros_context):
    import rclpy
    from ltdm_msgs_py.ros import declare_params
    from rclpy.parameter import Parameter

    node = rclpy.create_node(
        "convert_params_override", context=ros_context, parameter_overrides=[Parameter("mode", value="nope")]
    )
    try:
        with pytest.raises(ParameterError, match="mode"):
            declare_params(node, PSET)
    finally:
        node.destroy_node()


@pytest.mark.ros
def test_an_out_of_range_override_is_refused_in_the_specs_words(ros_context):
    """rclpy's descriptor range refused it first, in its own words ("Invalid parameter value
    (5.0) ..."); the node now says what ``ltdm run`` says for the same value."""
    import rclpy
    from ltdm_msgs_py.ros import declare_params
    from rclpy.parameter import Parameter

    with pytest.raises(ParameterError) as spec:
        PSET.validate({"gain": 5.0})
    node = rclpy.create_node(
        "convert_params_range", context=ros_context, parameter_overrides=[Parameter("gain", value=5.0)]
    )
    try:
        with pytest.raises(ParameterError) as got:
            declare_params(node, PSET)
    finally:
        node.destroy_node()
    assert str(got.value) == str(spec.value) and "Invalid parameter value" not in str(got.value)


@pytest.mark.ros
def test_declare_params_coerces_a_parameter_file_as_the_runner_does(ros_context, tmp_path):
    """A YAML parameter file (as a launch file passes it) with ints for doubles and floats for ints."""
    import rclpy
    from ltdm_msgs_py.ros import declare_params
    from rclpy.parameter import Parameter

    f = tmp_path / "p.yaml"
    f.write_text(
        "convert_params_file:\n  ros__parameters:\n    gain: 1\n    iterations: 3.0\n    weights: [1, 2, 3]\n"
    )
    node = rclpy.create_node(
        "convert_params_file", context=ros_context, cli_args=["--ros-args", "--params-file", str(f)]
    )
    try:
        values = declare_params(node, PSET)
        expected = PSET.validate({"gain": 1, "iterations": 3.0, "weights": [1, 2, 3]}, partial=True)
        assert (
            {k: values[k] for k in expected}
            == expected
            == {"gain": 1.0, "iterations": 3, "weights": [1.0, 2.0, 3.0]}
        )
        assert (
            node.get_parameter("gain").type_ is Parameter.Type.DOUBLE
            and node.get_parameter("gain").value == 1.0
        )
        assert node.get_parameter("iterations").type_ is Parameter.Type.INTEGER
        assert list(node.get_parameter("weights").value) == [1.0, 2.0, 3.0]
    finally:
        node.destroy_node()
    f.write_text("convert_params_bad:\n  ros__parameters:\n    iterations: 2.5\n")
    node = rclpy.create_node(
        "convert_params_bad", context=ros_context, cli_args=["--ros-args", "--params-file", str(f)]
    )
    try:  # the spec's reason, the one `ltdm run` gives
        with pytest.raises(ParameterError, match="iterations: expected an integer, got 2.5"):
            declare_params(node, PSET)
    finally:
        node.destroy_node()


def test_a_number_too_large_for_a_double_is_a_parameter_error():
    with pytest.raises(ParameterError, match="gain: expected a number"):
        PSET["gain"].validate(10**400)
    with pytest.raises(ParameterError, match="weights: expected a list of numbers"):
        PSET["weights"].validate([1, 10**400, 1])


# ---------------------------------------------------------------- odd inputs


@pytest.mark.parametrize("kind", PROVIDERS)
def test_odd_messages_give_conversion_errors(kind):
    types = types_of(kind)
    f = np.linspace(2, 100, 15)
    strided = convert.tension_command_msg(f, types=types)
    strided.layout.dim[0].stride = 99
    with pytest.raises(ConversionError, match="stride 99 is not the size 15"):
        convert.msg_to_tension_command(strided)
    strided.layout.dim[0].stride = 0  # left unset by a hand-written publisher: still a 1-D array
    np.testing.assert_array_equal(convert.msg_to_tension_command(strided), f)
    for level in (1.0, True, "1"):
        with pytest.raises(ConversionError, match="level"):
            convert.diagnostic_array_msg(0.0, [{"name": "x", "level": level}], types=types)
    assert (
        convert.diagnostic_array_to_dicts(
            convert.diagnostic_array_msg(0.0, [{"name": "x", "level": np.int64(1)}], types=types)
        )[0]["level"]
        == "WARN"
    )
    with pytest.raises(ConversionError, match="NUL character at 1"):
        convert.string_msg("a\0b", types=types)
    with pytest.raises(ConversionError, match="at least one name"):
        convert.CdrWriter.joint_state([])


def test_raw_decoder_fast_path_refuses_trailing_bytes_as_the_full_decoder_does():
    dec = convert.RawDecoder.tension_command(plain_types())
    f = np.linspace(2, 100, 15)
    data = convert.CdrWriter.tension_command().fill(f)
    np.testing.assert_array_equal(dec.decode(data), f)
    with pytest.raises(ConversionError, match="size mismatch"):  # rosbags' own words, from the full decoder
        dec.decode(data + bytes(100))
    if (
        importlib.util.find_spec("rclpy") is not None
    ):  # rclpy's bytes (alignment slack at the end) take the fast path
        from rclpy.serialization import serialize_message

        rt = ros_types()
        raw = serialize_message(convert.tension_command_msg(f, types=rt))
        np.testing.assert_array_equal(convert.RawDecoder.tension_command(rt).decode(raw), f)


def test_a_command_without_a_layout_is_a_plain_command_of_15_values():
    """``ros2 topic pub /ltdm/tension_command std_msgs/msg/Float64MultiArray "{data: [...]}"``
    sends no layout: 15 finite values are a plain command; other sizes, NaN or an offset are
    refused with what is wrong, by the full decoder and by the raw one."""
    types = plain_types()
    f = np.linspace(3.0, 40.0, 15)

    def bare(data, offset=0):
        layout = types.make("std_msgs/msg/MultiArrayLayout", dim=[], data_offset=offset)
        return types.make("std_msgs/msg/Float64MultiArray", layout=layout, data=types.float_seq(data))

    t, local = convert.msg_to_command(bare(f))
    np.testing.assert_array_equal(t, f)
    assert local is None
    with pytest.raises(ConversionError, match=r"tension command \(no layout\): expected 15 values, got 14"):
        convert.msg_to_command(bare(f[:14]))
    with pytest.raises(ConversionError, match=r"no layout\): value 3 is nan"):
        convert.msg_to_command(bare(np.where(np.arange(15) == 3, np.nan, f)))
    with pytest.raises(ConversionError, match="data_offset 2 is not 0"):
        convert.msg_to_command(bare(f, offset=2))
    # the raw path the sim and the driver take
    raw = types.serialize(bare(f), "std_msgs/msg/Float64MultiArray")
    t, local = convert.RawDecoder.command(types).decode(raw)
    np.testing.assert_array_equal(t, f)
    assert local is None
