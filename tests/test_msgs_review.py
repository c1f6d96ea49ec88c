"""Defects a review of ltdm_msgs_py found (convert, params, arm), each pinned by a test."""

import math
from fractions import Fraction

import numpy as np
import pytest
from conftest import wait_for
from ltdm_msgs_py.errors import ConversionError, ParameterError
from ltdm_msgs_py.msgtypes import plain_types, ros_types
from ltdm_msgs_py.params import Param, ParamSet

from ltdm_msgs_py import convert

# ---------------------------------------------------------------- FixedLayout.encode


def test_fixed_layout_without_float_blocks_encodes_the_stamp():
    """A Clock, or a JointState with no names, has no float block: encode packs the stamp only."""
    t = -1_500_000_001
    clock = convert.FixedLayout.clock()
    assert (
        clock.encode(t)
        == convert.CdrWriter.clock().fill(t)
        == plain_types().serialize(convert.clock_msg(t, plain_types(), ns=True))
    )
    empty = convert.FixedLayout.joint_state(())
    got = empty.encode(t)
    assert len(got) == empty.size
    assert got == plain_types().serialize(convert.joint_state_msg(t, (), (), types=plain_types(), ns=True))
    stamps, blocks = empty.decode(np.frombuffer(got, np.uint8)[None, :])
    assert stamps.tolist() == [t] and blocks == []


@pytest.mark.parametrize("stamp_ns", [-(2**31) * 10**9 - 1, 2**31 * 10**9, 2**63])
def test_fixed_layout_refuses_a_stamp_beyond_int32_seconds(stamp_ns):
    """As CdrWriter.fill and the message writers do: a ConversionError, not a struct.error."""
    for layout, blocks in (
        (convert.FixedLayout.point_stamped(), (np.zeros(3),)),
        (convert.FixedLayout.clock(), ()),
    ):
        with pytest.raises(ConversionError, match="does not fit builtin_interfaces/Time"):
            layout.encode(stamp_ns, *blocks)
    edge = (2**31) * 10**9 - 1  # the last stamp that fits
    assert convert.FixedLayout.clock().encode(edge) == convert.CdrWriter.clock().fill(edge)


# ---------------------------------------------------------------- ns_from_sec


def _nearest_ns(t):
    return round(Fraction(t) * 10**9)  # the float's exact value; ties to even


def test_ns_from_sec_is_the_nearest_ns_of_the_exact_value():
    rng = np.random.default_rng(11)
    ts = np.concatenate(
        [
            rng.uniform(-60, 60, 3000),
            rng.uniform(1e4, 1e6, 3000),  # t * 1e9 rounded: 1 ns off in ~4 %
            rng.uniform(1e6, 2e6, 1000),
            rng.uniform(1.7e9, 1.8e9, 3000),  # epoch scale: t * 1e9 is a multiple of 256 ns
            -rng.uniform(1.7e9, 1.8e9, 1000),
        ]
    ).tolist()
    ts += [0.0, -0.0, 5e-324, -5e-324, 0.5e-9, 1.5e-9, 2.5e-9, -0.5e-9, 1 / 1024, 914835.1459288945]
    ts += [k / 1000 for k in range(2000)] + [1e6 + k / 1000 for k in range(100)]
    bad = [t for t in ts if convert.ns_from_sec(t) != _nearest_ns(t)]
    assert not bad, bad[:5]
    assert convert.ns_from_sec(914835.1459288945) == 914835145928895  # was ...894
    assert convert.ns_from_sec(1 / 1024) == 976562  # exactly 976562.5 ns: ties to even
    assert all(type(convert.ns_from_sec(t)) is int for t in (1.5, np.float64(1.5), 3, 1.7e9))
    assert convert.ns_from_sec(np.float64(12.345)) == 12_345_000_000
    # a wall-clock time survives float s -> Time -> float s
    t = 1704131100.389682
    assert convert.time_to_sec(convert.time_msg(t)) == t
    assert convert.time_to_ns(convert.time_msg(t)) == _nearest_ns(t)


def test_ns_from_sec_refuses_what_does_not_fit_int64_ns():
    over = 2.0**63 / 1e9  # this float is 2**63 + 574 ns
    assert _nearest_ns(over) > 2**63 - 1
    edge = math.nextafter(over, 0)  # the largest float whose ns fit: 2**63 - 1333 ns
    for t in (edge, -edge, 9e9, 9.2e9, -9.2e9):
        assert convert.ns_from_sec(t) == _nearest_ns(t)
    for t in (over, -over, 1e10, 1e300, -1e300, 1.7976931348623157e308):
        with pytest.raises(ConversionError, match="does not fit int64 nanoseconds"):
            convert.ns_from_sec(t)
        with pytest.raises(ConversionError):  # not an OverflowError
            convert.time_msg(t)
    for t in (float("nan"), float("inf"), -float("inf")):
        with pytest.raises(ConversionError, match="not finite"):
            convert.ns_from_sec(t)
    with pytest.raises(ConversionError, match="does not fit builtin_interfaces/Time"):
        convert.time_msg(2.0**31)
    assert convert.time_msg(-(2.0**31)).sec == -(2**31)


# ---------------------------------------------------------------- params


def test_a_double_array_refuses_bools_as_a_double_does():
    d = Param("gain", "double", 1.0, "a double")
    a = Param("posture", "double_array", [0.0, 0.0], "a double array", min=-2.0, max=2.0, length=2)
    with pytest.raises(ParameterError, match="gain: expected a number, got True"):
        d.validate(True)
    for v in ([True, False], [True, 1.5], (0.5, False)):
        with pytest.raises(ParameterError, match="posture: expected a list of numbers"):
            a.validate(v)
    assert a.validate([1, 1.5]) == [1.0, 1.5]  # ints still are numbers
    with pytest.raises(ParameterError, match="posture"):
        ParamSet((a,)).validate({"posture": [False, True]})


def test_a_default_is_kept_as_its_parameters_type():
    y = Param("y", "double", 1, "double, int default", min=0.0, max=10.0)
    x = Param("x", "int", 2.0, "int, float default", min=0, max=10)
    w = Param("w", "double_array", (1, 2), "array, tuple of ints")
    b = Param("b", "bool", "true", "bool, text default")
    assert (type(y.default), y.default) == (float, 1.0)
    assert (type(x.default), x.default) == (int, 2)
    assert w.default == [1.0, 2.0] and all(type(v) is float for v in w.default)
    assert b.default is True
    assert ParamSet((y, x)).defaults() == {"y": 1.0, "x": 2}
    assert y == Param("y", "double", 1.0, "double, int default", min=0.0, max=10.0)
    with pytest.raises(ParameterError, match="above the maximum"):
        Param("z", "double", 11, "out of range", max=10.0)


@pytest.mark.ros
def test_an_int_default_for_a_double_declares_a_double(ros_context):
    import rclpy
    from ltdm_msgs_py.ros import declare_params
    from rclpy.parameter import Parameter

    node = rclpy.create_node("msgs_review_param_type", context=ros_context)
    try:
        spec = ParamSet((Param("y", "double", 1, "a double", min=0.0, max=10.0),))
        assert declare_params(node, spec) == {"y": 1.0}
        assert node.get_parameter("y").type_ is Parameter.Type.DOUBLE
        r = node.set_parameters([Parameter("y", value=2.5)])[0]
        assert r.successful, r.reason
        assert node.get_parameter("y").value == 2.5
    finally:
        node.destroy_node()


# ---------------------------------------------------------------- RawDecoder


@pytest.mark.parametrize("kind", ["plain", "ros"])
@pytest.mark.parametrize("fields", [1, 2])
def test_raw_decoder_decodes_empty_fields_alike_on_both_paths(fields, kind):
    """An empty velocity/effort decodes to the same all-NaN array, read-only, on the fast path
    and on the full one (the docstring: the same result): a caller that wrote into it would
    fail on both, not corrupt every later message on one."""
    if kind == "ros":
        pytest.importorskip("rclpy")
    T = ros_types() if kind == "ros" else plain_types()
    dec = convert.RawDecoder.muscles(T)
    x = np.linspace(0.1, 1.5, 15)
    fast_bytes = convert.CdrWriter.joint_state(convert.arm.MUSCLE_NAMES, fields).fill(7, *[x] * fields)
    slow_bytes = convert.serialize(  # another frame: not the fast layout, the same values
        convert.muscles_msg(7, *[x] * fields, frame_id="elsewhere", types=T, ns=True)
    )
    a = dec.decode(fast_bytes)
    b = dec.decode(fast_bytes)
    c = dec.decode(slow_bytes)
    d = dec.decode(slow_bytes)
    assert (dec.fast_hits, dec.slow_hits) == (2, 2)
    for got in (a, b, c, d):
        assert got[0] == 7
        for arr in got[1 : 1 + fields]:
            np.testing.assert_array_equal(arr, x)
            assert arr.flags.writeable
        for arr in got[1 + fields :]:
            assert arr.shape == (15,) and np.isnan(arr).all()
            assert not arr.flags.writeable
    for i in range(1, 4):
        absent = i > fields
        assert a[i].flags.writeable == c[i].flags.writeable == (not absent)
        if absent:
            assert a[i] is b[i] is c[i] is d[i]  # one shared array, never a copy per message
            with pytest.raises(ValueError, match="read-only"):
                c[i][0] = 1.0
        else:  # filled fields: the caller's own
            assert not np.shares_memory(a[i], b[i]) and not np.shares_memory(c[i], d[i])
    # the converter itself still gives fresh arrays (a message's own)
    assert convert.msg_to_muscles(T.deserialize(slow_bytes, "sensor_msgs/msg/JointState"))[3].flags.writeable


def test_defaults_hand_out_copies_of_list_defaults():
    """ParamSet.defaults() returned the spec's own lists: a caller appending to one changed the
    default of every later user (the sim's initial_posture, for one)."""
    spec = ParamSet((Param("w", "double_array", [1.0, 2.0], "weights"), Param("g", "double", 1.0, "gain")))
    d = spec.defaults()
    d["w"].append(3.0)
    assert spec.defaults() == {"w": [1.0, 2.0], "g": 1.0}
    assert spec.by_name["w"].default == [1.0, 2.0]


def test_tension_problem_fast_path_agrees_with_the_rule_at_the_bounds():
    """The float64 (15,) fast path refuses exactly what the rule refuses: the bounds themselves
    pass, one ulp beyond fails, NaN/inf fail, and a refusal keeps its text (names the channel)."""
    from ltdm_msgs_py import arm, command

    lo, hi = np.asarray(arm.MIN_TENSION), np.asarray(arm.MAX_TENSION)
    edges = (lo, hi, np.nextafter(lo, -np.inf), np.nextafter(hi, np.inf), np.nextafter(lo, np.inf))
    rng = np.random.default_rng(8)
    for _ in range(3000):
        x = rng.uniform(lo - 1.0, hi + 1.0)
        for i in rng.integers(0, 15, rng.integers(0, 4)):
            x[i] = rng.choice([np.nan, np.inf, -np.inf, edges[rng.integers(len(edges))][i]])
        inside = bool(np.all(x >= lo) and np.all(x <= hi))
        why = command.tension_problem(x)
        assert (why is None) == inside, (x, why)
        # the same values as a list take the general path: the same verdict and text
        assert command.tension_problem(list(x)) == why
    assert command.tension_problem(lo.copy()) is None and command.tension_problem(hi.copy()) is None
    x = hi.copy()
    x[4] = np.nextafter(hi[4], np.inf)
    assert arm.MUSCLE_NAMES[4] in command.tension_problem(x)


def test_the_driver_state_names_are_the_drivers_and_the_sims():
    """topics.DRIVER_STATES (what the controller reacts to) are the driver's state values, and
    every state the sim node can be in is one of them."""
    import re
    from pathlib import Path

    from ltdm_driver.safety import State

    from ltdm_msgs_py import topics

    assert tuple(s.value for s in State) == topics.DRIVER_STATES
    assert topics.ACTUATED_STATE in topics.DRIVER_STATES
    import ltdm_sim.sim_node as sim_node

    text = Path(sim_node.__file__).read_text()
    used = set(re.findall(r'_set_state\("(\w+)"', text)) | set(re.findall(r'self\.state = "(\w+)"', text))
    assert used and used <= set(topics.DRIVER_STATES), used


@pytest.mark.ros
def test_a_second_publisher_on_a_command_topic_is_counted(ros_context):
    """Two controllers commanding one arm interleave with no error anywhere (the sim steps on
    each, the driver applies the newest): the nodes count the publishers and say it."""
    import rclpy
    from ltdm_msgs_py.ros import PublisherWatch
    from std_msgs.msg import Float64MultiArray

    node = rclpy.create_node("watch_test", context=ros_context)
    a = rclpy.create_node("watch_test_a", context=ros_context)
    b = rclpy.create_node("watch_test_b", context=ros_context)
    try:
        watch = PublisherWatch(node, "/ltdm_watch_test/command")
        assert watch.check() == 0
        a.create_publisher(Float64MultiArray, "/ltdm_watch_test/command", 1)
        assert wait_for(lambda: watch.check() == 1)
        b.create_publisher(Float64MultiArray, "/ltdm_watch_test/command", 1)
        assert wait_for(lambda: watch.check() == 2) and watch.count == 2
    finally:
        for n in (node, a, b):
            n.destroy_node()
