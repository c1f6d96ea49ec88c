"""The command's local term (ltdm_msgs_py.command): its law, its message, and what the
driver (over real UDP to the hub emulator) and the sim apply; the driver's in-process
controller."""

from __future__ import annotations

import time

import numpy as np
import pytest
from conftest import enable_when_ready, start_first_trial
from ltdm_msgs_py.errors import ConversionError

from ltdm_msgs_py import arm, command, convert, wire

N = arm.N_MUSCLES
LO, HI = np.array(arm.MIN_TENSION), np.array(arm.MAX_TENSION)


def _local(k=3.0e4, length=0.3, sustained=None):
    s = LO + 4.0 if sustained is None else sustained
    return command.LocalTerm(np.full(N, k), np.full(N, length), np.asarray(s, dtype=float))


def test_the_law_first_cycle_then_sustained_bounded_and_clipped():
    t = LO + 20.0
    local = _local(k=1.0e5, sustained=LO + 5.0)
    now = np.full(N, 0.3)
    # fresh and unmoved: exactly the command's tension
    assert np.array_equal(command.apply(t, local, True, now), t)
    # later cycles: the sustained tension, corrected by the stiffness for the lengths measured
    moved = now + 1e-4  # 0.1 mm longer: +10 N
    np.testing.assert_allclose(command.apply(t, local, False, moved), LO + 15.0, rtol=1e-12)
    np.testing.assert_allclose(command.apply(t, local, True, moved), LO + 30.0, rtol=1e-12)
    # the correction is bounded, the result within the cable limits
    far = now + 0.05
    np.testing.assert_allclose(command.apply(t, local, True, far), np.minimum(t + command.LOCAL_LIMIT, HI))
    assert np.array_equal(command.apply(t, local, False, now - 0.05), LO)
    # a length not measured (NaN) corrects nothing for its muscle; no measurement at all: none
    bad = moved.copy()
    bad[3] = np.nan
    out = command.apply(t, local, False, bad)
    assert out[3] == local.sustained[3] and out[4] == pytest.approx(LO[4] + 15.0)
    assert np.array_equal(command.apply(t, local, False, None), local.sustained)
    # a plain command is held as it is
    assert np.array_equal(command.apply(t, None, False, moved), t)


@pytest.mark.parametrize(
    "field,value,words",
    [
        ("stiffness", -1.0, "stiffness of"),
        ("stiffness", 2 * command.MAX_STIFFNESS, "stiffness of"),
        ("stiffness", np.nan, "stiffness of"),
        ("length", 0.0, "length of"),
        ("length", np.inf, "length of"),
        ("sustained", 0.0, "sustained tension of"),
        ("sustained", 1e6, "sustained tension of"),
    ],
)
def test_a_bad_local_term_is_refused_with_its_muscle_and_range(field, value, words):
    local = _local()._asdict()
    local[field] = local[field].copy()
    local[field][2] = value
    why = command.local_term_problem(**local)
    assert why and words in why and arm.MUSCLE_NAMES[2] in why
    with pytest.raises(ConversionError, match=words):
        convert.impedance_command_msg(LO + 1.0, **local)
    assert command.local_term_problem(*_local()) is None
    assert "15 values" in command.local_term_problem(np.ones(3), np.ones(N), np.ones(N))


def test_the_message_round_trips_and_the_fast_writer_and_decoder_agree():
    t, local = LO + 7.0, _local(sustained=LO + 3.0)
    msg = convert.impedance_command_msg(t, *local)
    assert [(d.label, d.size, d.stride) for d in msg.layout.dim] == [("field", 4, 60), ("muscles", 15, 15)]
    raw = convert.serialize(msg)
    assert convert.CdrWriter.impedance_command().fill(t, *local) == raw
    for got in (convert.msg_to_command(msg), convert.RawDecoder.command().decode(raw)):
        assert np.array_equal(got[0], t)
        for a, b in zip(got[1], local, strict=True):
            assert np.array_equal(a, b)
    # a plain command: no local term, by both ways
    plain = convert.tension_command_msg(t)
    assert convert.msg_to_command(plain)[1] is None
    dec = convert.RawDecoder.command()
    assert dec.decode(convert.serialize(plain))[1] is None and dec.fast_hits == 1
    # bytes with a bad term take the full path and its message
    bad = convert.CdrWriter.impedance_command().fill(t, -local.stiffness, local.length, local.sustained)
    with pytest.raises(ConversionError, match="stiffness of"):
        dec.decode(bad)
    # other layouts are refused, with what they are
    from ltdm_msgs_py.msgtypes import plain_types

    types = plain_types()
    dims = [
        types.make("std_msgs/msg/MultiArrayDimension", label="rows", size=4, stride=60),
        types.make("std_msgs/msg/MultiArrayDimension", label="muscles", size=15, stride=15),
    ]
    odd = types.make(
        "std_msgs/msg/Float64MultiArray",
        layout=types.make("std_msgs/msg/MultiArrayLayout", dim=dims, data_offset=0),
        data=types.float_seq(np.ones(60)),
    )
    with pytest.raises(ConversionError, match="layout"):
        convert.msg_to_command(odd)


def test_the_sim_applies_the_term_at_its_lengths_exactly_when_in_time():
    pytest.importorskip("mujoco")
    from ltdm_sim.sim_node import SIM_PARAMS, SimCore

    core = SimCore(SIM_PARAMS.validate({}))
    l0 = np.array(core.measurement.muscle_length)
    t = LO + 6.0
    local = command.LocalTerm(np.full(N, 5e4), l0, LO + 2.0)
    m = core.on_command(t, local)  # lock-step: answers the measurement it was computed at
    np.testing.assert_allclose(m.tension, t, atol=1e-9)  # the motors' tension (no effects)
    # realtime: the first tick the tension, later ticks the sustained one plus the stiffness
    core.latch(t, time.monotonic(), local)
    l1 = np.array(core.measurement.muscle_length)
    first = core.tick(time.monotonic())
    corr1 = np.clip(5e4 * (l1 - l0), -command.LOCAL_LIMIT, command.LOCAL_LIMIT)
    np.testing.assert_allclose(first.tension, np.clip(t + corr1, LO, HI), atol=1e-9)  # its tension
    later = core.tick(time.monotonic())
    corr = np.clip(5e4 * (np.asarray(first.muscle_length) - l0), -command.LOCAL_LIMIT, command.LOCAL_LIMIT)
    np.testing.assert_allclose(later.tension, np.clip(LO + 2.0 + corr, LO, HI), atol=1e-9)
    assert (
        core.check(t, command.LocalTerm(-local.stiffness, l0, LO)) is None and "stiffness" in core.last_error
    )


@pytest.fixture
def driver_on_hub(frozen_heap):
    pytest.importorskip("mujoco")
    from ltdm_driver.core import DriverConfig, DriverCore
    from ltdm_driver.safety import SafetyConfig, State
    from ltdm_sim.hub_emulator import HubConfig, HubEmulator
    from test_driver_link import wait_for

    hub = HubEmulator(None, HubConfig(command_timeout_s=0.2, seed=3)).start()
    core = DriverCore(
        DriverConfig(
            hub_port=hub.address[1],
            safety=SafetyConfig(
                command_timeout_s=0.5, feedback_timeout_s=0.5, late_limit=900, late_window=1000
            ),
        )
    )
    core.start()
    try:
        assert wait_for(lambda: core.state is State.CONNECTED and core.latest is not None, 30.0)
        yield hub, core
    finally:
        core.close()
        hub.stop()


def test_the_driver_sends_the_tension_once_then_the_sustained_one_with_the_stiffness(driver_on_hub):
    from ltdm_driver.safety import State
    from test_driver_link import wait_for

    hub, core = driver_on_hub
    enable_when_ready(core)
    l0 = np.array(core.latest.muscle_length) - 4e-3  # 4 mm shorter than measured: +20 N
    local = command.LocalTerm(np.full(N, 5e3), l0, LO + 5.0)
    n0 = len(hub.received)
    core.submit_command(LO + 30.0, local=local)
    assert wait_for(lambda: len(hub.received) > n0 + 20, 10.0)
    sent = np.array([r.command.tensions for r in list(hub.received)[n0:]])
    # 4 mm at 5 kN/m is 20 N: the first command ~50 N over the pretension, then ~25 N
    # (the arm moves under the new tensions, roughly with time squared: the next 5 commands,
    # 5 ms at 1 kHz, 0.3 mm and 1.5 N in the 20 ms a stalled driver thread may make of them)
    first = int(np.flatnonzero(np.all(sent > LO + 40.0, axis=1))[0])
    assert np.all(np.abs(sent[first] - (LO + 50.0)) < 3.0), sent[first]
    later = sent[first + 1 : first + 6]
    assert np.all(np.abs(later - (LO + 25.0)) < 4.0), later.max(axis=0)
    assert core.state is State.ENABLED


def test_an_in_process_controller_commands_each_cycle_and_its_failure_stops_the_arm(driver_on_hub):
    from ltdm_driver.safety import CommandError, State
    from test_driver_link import wait_for

    hub, core = driver_on_hub
    calls = []

    def controller(state):
        calls.append(state.t)
        return LO + 3.0 + (len(calls) % 2), None

    core.controller = controller
    enable_when_ready(core)
    assert wait_for(lambda: len(calls) > 200, 10.0)
    got = [r.command.tensions for r in list(hub.received)[-50:]]
    assert all(np.allclose(t, LO + 3.0) or np.allclose(t, LO + 4.0) for t in got)
    assert len(set(calls)) == len(calls)  # one call per fresh state, never twice the same
    with pytest.raises(CommandError, match="in-process controller"):
        core.submit_command(LO + 1.0)  # the topic's commands are refused meanwhile
    core.controller = lambda state: 1 / 0
    assert wait_for(lambda: core.state is State.FAULT, 10.0)
    assert (
        "in-process controller" in core.safety.fault_reason
        and "ZeroDivisionError" in core.safety.fault_reason
    )
    assert wait_for(lambda: np.allclose(hub.received[-1].command.tensions, LO), 10.0)


def test_the_hill_models_stiffness_is_its_tendons_slope_at_the_fiber_length_of_the_last_step():
    pytest.importorskip("mujoco")
    from ltdm_control.build import build_muscles, control_model

    model = control_model()
    mus = build_muscles(model)
    l_mt = np.asarray(model.muscle_lengths_at(arm.JOINT_MID), dtype=float)
    mus.reset(l_mt, 0.2)
    mus.step(np.full(N, 0.3), l_mt, np.zeros(N))
    k = mus.stiffness(l_mt)
    lm = mus._lm.copy()  # the fiber held: the tendon alone stretches

    def tendon_force(l):
        from ltdm_control.muscle import f_t

        c = mus._c
        return mus._f0 * f_t(mus._strain(lm, l), mus._eps0, c.k_toe, c.f_toe)

    h = 1e-7
    numeric = (tendon_force(l_mt + h) - tendon_force(l_mt - h)) / (2 * h)
    np.testing.assert_allclose(k, numeric, rtol=1e-5)
    assert np.all(k > 1e3) and np.all(k < command.MAX_STIFFNESS)
    assert np.all(mus.stiffness(l_mt - 0.05) == 0.0)  # slack tendons: no stiffness
    # a command on a cable limit cannot follow: 0 there; the numpy reference says the same
    f = LO + 5.0
    f[3], f[5] = LO[3], HI[5]
    on_limits = mus.stiffness(l_mt, f, (LO, HI))
    assert on_limits[3] == on_limits[5] == 0.0 and np.array_equal(
        np.delete(on_limits, [3, 5]), np.delete(k, [3, 5])
    )
    if mus.backend == "numba":
        mus._kernel_ready = False  # the numpy path of the same model
        try:
            np.testing.assert_allclose(mus.stiffness(l_mt, f, (LO, HI)), on_limits, rtol=1e-13)
            np.testing.assert_allclose(mus.stiffness(l_mt), k, rtol=1e-13)
        finally:
            mus._kernel_ready = True


def test_the_sessions_sustained_tension_is_the_command_without_the_one_period_lead():
    pytest.importorskip("mujoco")
    from conftest import sine_trajectory
    from ltdm_control.build import build_session, control_model
    from ltdm_sim.effects import EffectsConfig
    from ltdm_sim.plant import ArmPlant, PlantConfig

    model = control_model()
    traj = sine_trajectory(model, 0.5)
    for comp, leads in (({}, False), ({"compensation.force_lag_tau": 0.005}, True)):
        values = {"experiment.iterations": 1, "experiment.return_mode": "reset", **comp}
        s = build_session(values, model=model, trajectory=traj)
        plant = ArmPlant(PlantConfig(effects=EffectsConfig(force_lag_tau=0.005)))
        m = start_first_trial(s, plant, traj.q[0])
        diffs = []
        for _ in range(300):  # the trial: the arm moves, the wanted tensions change
            f = s.on_measurement(m)
            assert np.all(s.sustained >= LO) and np.all(s.sustained <= HI)
            diffs.append(np.abs(f - s.sustained).max())
            m = plant.step(f)
        # without the force-lag inverse the command is the sustained tension; with it, a lead
        assert bool(max(diffs) > 0.1) is leads, max(diffs)


def test_the_controller_core_on_a_drivers_state_stamps_by_the_hubs_clock():
    pytest.importorskip("mujoco")
    from types import SimpleNamespace

    from conftest import sine_trajectory
    from ltdm_control.build import control_model
    from ltdm_control.controller_node import ALL_NODE_PARAMS, ControllerCore

    from ltdm_control import ControlError

    model = control_model()
    traj = sine_trajectory(model, 0.5)
    values = ALL_NODE_PARAMS.validate({"direct_driver": True, "ee_source": "model"})
    core = ControllerCore(values, model=model, trajectory=traj)
    q = np.array(traj.q[0])
    l_mt = np.asarray(model.muscle_lengths_at(q), dtype=float)

    def state(t):
        return SimpleNamespace(
            t=t, q=q, qd=np.zeros(7), muscle_length=l_mt, muscle_velocity=np.zeros(N), tension=LO + 5
        )

    outs = [core.direct(state(10.0 + 1e-3 * i)) for i in range(5)]
    assert all(o is not None and o.local is not None for o in outs)
    assert core.direct(state(10.004)) is None  # the same state again: answered already
    t_first = core.session._t_last
    core.direct(state(10.006))  # two periods later: the stamp says so, not a count
    assert core.session._t_last - t_first == pytest.approx(0.002, abs=1e-6)  # (float s at ~1e9 s)
    assert abs(core.session._t_last - time.time()) < 5.0  # on the wall clock, like the topics
    core.direct(state(0.5))  # the hub's clock went back: a restarted hub
    assert core.steps == 7
    with pytest.raises(ControlError, match="ee_source"):
        ControllerCore(ALL_NODE_PARAMS.validate({"direct_driver": True}), model=model, trajectory=traj)


def test_the_per_period_check_of_a_local_term_agrees_with_the_full_one():
    """local_term_problem's one-pass check of three float64 (15,) arrays accepts exactly what
    its element-by-element check accepts (lists take the latter), at the edges too: a valid
    term with 0 to 3 values replaced by edge values (bounds, the next float past them, -0.0,
    the smallest positive float, NaN, inf)."""
    from hypothesis import given, settings
    from hypothesis import strategies as st

    tiny = np.nextafter(0.0, 1.0)
    edges = [
        0.0, -0.0, tiny, -tiny, 1e-3, 5.0, np.nextafter(5.0, 6.0), 1e6, np.nextafter(1e6, 2e6),
        2.0, np.nextafter(2.0, 0.0), 200.0, np.nextafter(200.0, 201.0), 400.0, 600.0, 600.5,
        np.nan, np.inf, -np.inf, -1.0,
    ]  # fmt: skip
    base = np.concatenate((np.full(15, 100.0), np.full(15, 0.2), np.asarray(arm.MIN_TENSION) + 1.0))
    change = st.tuples(st.integers(0, 44), st.sampled_from(edges) | st.floats(-10.0, 2e6))

    @settings(max_examples=500, deadline=None)
    @given(st.lists(change, max_size=3))
    def agree(changes):
        x = base.copy()
        for i, v in changes:
            x[i] = v
        k, l0, t1 = x[:15].copy(), x[15:30].copy(), x[30:].copy()
        fast = command.local_term_problem(k, l0, t1)
        full = command.local_term_problem(list(k), list(l0), list(t1))
        assert fast == full, (changes, fast, full)

    agree()
    assert command.local_term_problem(base[:15].copy(), base[15:30].copy(), base[30:].copy()) is None


def test_a_stale_command_with_a_local_term_leaves_exactly_the_pretension(driver_on_hub):
    """The driver's command watchdog: once the controller's command is older than
    ``command_timeout_s`` the hub is sent exactly ``arm.MIN_TENSION``, still enabled, and not the
    stale command's local term (its sustained tension corrected by its stiffness) applied to
    the pretension: a controller that stopped must not go on pulling through the muscles'
    stiffness at lengths it no longer watches."""
    from ltdm_driver.safety import State
    from test_driver_link import wait_for

    hub, core = driver_on_hub
    enable_when_ready(core)
    l0 = np.array(core.latest.muscle_length) - 4e-3  # 4 mm shorter than measured: +20 N
    local = command.LocalTerm(np.full(N, 5e3), l0, LO + 10.0)
    seq0 = hub.received[-1].command.seq

    def enabled_after(seq):  # by sequence number: the hub's log keeps its latest 1000 only
        got = [r.command for r in list(hub.received)]
        return [c for c in got if c.seq > seq and c.flags & wire.FLAG_ENABLE]

    def pretension(c):
        return np.array_equal(c.tensions, LO)

    core.submit_command(LO + 10.0, local=local)  # once: the driver's 0.5 s time-out then passes
    # the term was applied (the sustained tension and ~20 N of stiffness), then the pretension
    assert wait_for(lambda: any(np.all(c.tensions > LO + 20.0) for c in enabled_after(seq0)), 10.0)
    assert wait_for(lambda: any(pretension(c) for c in enabled_after(seq0)), 10.0), (
        core.counters["command_timeouts"],
        hub.received[-1].command.tensions,
    )
    first = next(c.seq for c in enabled_after(seq0) if pretension(c))
    assert wait_for(lambda: len(enabled_after(first)) >= 50, 10.0)
    held = enabled_after(first)
    assert all(pretension(c) for c in held), next(c.tensions for c in held if not pretension(c))
    assert core.counters["command_timeouts"] == 1 and core.state is State.ENABLED
