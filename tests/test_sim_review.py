"""The sim behaves as the driver below the controller: the review's findings, one test each.

Command limits and reasons, what /ltdm/tension_applied carries, fresh sensor noise per trial,
timers that run with use_sim_time, realtime lag accounting, the hub's rate bound and the
stall re-publish's lateness.
"""

import numpy as np
import pytest
from conftest import spin_until
from ltdm_sim.sim_node import SIM_PARAMS, SimCore

from ltdm_msgs_py import arm, command, convert, topics

LO = np.array(arm.MIN_TENSION)
HI = np.array(arm.MAX_TENSION)


def _bad_commands():
    one_high = LO.copy()
    one_high[7] = HI[7] + 1e-9
    nan = LO.copy()
    nan[3] = np.nan
    return {
        "zero": np.zeros(15),
        "negative": np.full(15, -50.0),
        "above max": np.full(15, 1000.0),
        "one channel just above": one_high,
        "just below pretension": LO - 1e-9,
        "nan": nan,
        "inf": np.full(15, np.inf),
        "14 values": np.full(14, 5.0),
        "not numeric": ["a"] * 15,
    }


@pytest.mark.parametrize("name", list(_bad_commands()))
def test_the_sim_refuses_what_the_driver_refuses_with_its_reason(name):
    from ltdm_driver.safety import CommandError, validate_tensions

    cmd = _bad_commands()[name]
    with pytest.raises(CommandError) as exc:
        validate_tensions(cmd)
    assert command.tension_problem(cmd) == str(exc.value)
    # lock-step: refused, counted, not answered, the plant does not advance
    core = SimCore(SIM_PARAMS.validate({}))
    t0 = core.plant.time
    assert core.on_command(cmd) is None
    assert core.rejected == 1 and core.commands == 0 and core.plant.time == t0
    assert core.last_reject_reason == str(exc.value)
    status = core.status()
    assert status["level"] == "WARN" and status["values"]["last_reject_reason"] == str(exc.value)
    assert str(exc.value) in status["values"]["last_error"] and status["message"] == "enabled"
    # realtime: the previous command is held
    rt = SimCore(SIM_PARAMS.validate({"mode": "realtime", "command_timeout_s": 1.0}))
    held = LO + 7.0
    assert rt.latch(held, 0.0)
    assert not rt.latch(cmd, 0.001) and rt.rejected == 1 and rt.commands == 1
    rt.tick(0.002)
    np.testing.assert_array_equal(rt.applied, held)


def test_the_limits_themselves_are_accepted_as_by_the_driver():
    from ltdm_driver.safety import validate_tensions

    core = SimCore(SIM_PARAMS.validate({}))
    for cmd in (LO, HI, 0.5 * (LO + HI)):
        validate_tensions(cmd)
        assert command.tension_problem(cmd) is None
        assert core.on_command(cmd) is not None
        np.testing.assert_array_equal(core.applied, cmd)
    assert core.rejected == 0 and core.commands == 3


def test_a_bad_local_term_is_refused_with_the_drivers_wording():
    core = SimCore(SIM_PARAMS.validate({}))
    l0 = core.measurement.muscle_length
    local = command.LocalTerm(np.full(15, -1.0), l0, LO)
    assert core.on_command(LO + 1.0, local) is None and core.rejected == 1
    assert core.last_reject_reason.startswith("tension command: local term: stiffness")


def test_tension_applied_is_what_the_plant_stepped_with_after_its_clip(monkeypatch):
    """Whatever gets past the check (here: a check switched off), the topic says what acted."""
    core = SimCore(SIM_PARAMS.validate({}))
    monkeypatch.setattr(core, "check", lambda t, local=None, **_: np.asarray(t, dtype=float))
    core.on_command(np.full(15, 1000.0))
    np.testing.assert_array_equal(core.applied, HI)
    np.testing.assert_array_equal(core.applied, core.plant.commanded_tension)
    core.on_command(np.full(15, -50.0))
    np.testing.assert_array_equal(core.applied, np.zeros(15))  # the plant's own clip is at 0
    assert core.applied_t == pytest.approx(arm.CONTROL_PERIOD)  # stamped with the period's start


def test_each_trial_gets_fresh_sensor_noise_on_the_same_arm():
    from ltdm_sim.effects import EffectsConfig
    from ltdm_sim.plant import ArmPlant, PlantConfig

    fx = EffectsConfig(angle_noise_std=3e-4, tension_noise_std=0.3, angle_bias_std=2e-3)

    def trial(p):
        out = []
        for _ in range(50):
            m = p.step(np.full(15, 20.0))
            out.append(np.concatenate([m.q - p.true_q, m.tension]))
        return np.array(out)

    p = ArmPlant(PlantConfig(effects=fx, seed=3))
    bias = p.effects.angle_bias.copy()
    first = trial(p)
    p.reset(keep_time=True)  # the next trial (return_mode=reset)
    second = trial(p)
    assert not np.array_equal(first, second), "the same noise again: a learner could cancel it"
    np.testing.assert_array_equal(p.effects.angle_bias, bias)  # the same arm: the same calibration
    # a full reset is a new run: the same seed, the same run
    p.reset()
    np.testing.assert_array_equal(trial(p), first)
    q = ArmPlant(PlantConfig(effects=fx, seed=3))
    np.testing.assert_array_equal(trial(q), first)


def test_realtime_catches_up_a_few_late_periods_and_counts_a_stall():
    from ltdm_sim.sim_node import MAX_CATCH_UP

    core = SimCore(SIM_PARAMS.validate({"mode": "realtime"}))
    dt = core.plant.dt
    core.start_clock(100.0)
    assert core.due(100.0) == 0 and core.due(100.0 + 0.5 * dt) == 0
    assert core.due(100.0 + 1.0 * dt) == 1
    assert core.due(100.0 + 1.2 * dt) == 0  # that period is done
    assert core.due(100.0 + 4.0 * dt) == 3 and core.late_periods == 2 and core.overruns == 0
    # a stall of 1 s: a bounded catch-up, the rest skipped and reported
    assert core.due(101.0 + 4.0 * dt) == MAX_CATCH_UP
    assert core.overruns == 1 and core.skipped_periods == 1000 - MAX_CATCH_UP
    assert core.due(101.0 + 5.0 * dt) == 1 and core.overruns == 1
    values = core.status()["values"]
    assert values["overruns"] == 1 and values["skipped_periods"] == 1000 - MAX_CATCH_UP
    assert float(values["lag_s"]) == pytest.approx((1000 - MAX_CATCH_UP) * dt)
    assert "overruns" not in SimCore(SIM_PARAMS.validate({})).status()["values"]  # lock-step


def test_the_stall_republish_comes_right_after_the_threshold():
    core = SimCore(SIM_PARAMS.validate({"stall_republish": 0.5}))
    core.note_command_time(10.0)
    assert not core.stall_due(10.6)  # no command yet: the startup re-publish does that
    core.on_command(LO + 1.0)
    core.note_command_time(20.0)
    assert not core.stall_due(20.49)
    assert core.stall_due(20.5)  # at the threshold, not up to one more threshold later
    assert not core.stall_due(20.6) and not core.stall_due(20.99)
    assert core.stall_due(21.0)  # then again every threshold while stalled
    off = SimCore(SIM_PARAMS.validate({"stall_republish": 0.0}))
    off.on_command(LO + 1.0)
    assert not off.stall_due(1e9)


def test_the_hub_refuses_a_rate_its_plant_cannot_run_at():
    from ltdm_sim.hub_emulator import MIN_RATE_HZ, HubConfig, HubEmulator, HubError
    from ltdm_sim.plant import MAX_PERIOD

    assert MIN_RATE_HZ == pytest.approx(1.0 / MAX_PERIOD)
    for rate in (1.0, 5.0, 9.99, float("nan"), 10_001.0):
        with pytest.raises(HubError, match=r"rate_hz=.*within \[10, 10000\] Hz.*at most 0.1 s"):
            HubConfig(rate_hz=rate)
    assert HubEmulator(None, HubConfig(rate_hz=MIN_RATE_HZ)).plant.dt == pytest.approx(MAX_PERIOD)


# -- over rclpy ---------------------------------------------------------------------------------


def _make_sim(ctx, **overrides):
    from ltdm_sim.sim_node import make_node
    from rclpy.parameter import Parameter

    return make_node(context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])


def _listener(ctx, sim, topic):
    import rclpy
    from ltdm_msgs_py.msgtypes import ros_types
    from ltdm_msgs_py.ros import qos_profile
    from rclpy.executors import SingleThreadedExecutor

    T = ros_types()
    node = rclpy.create_node("test_sim_review", context=ctx)
    got = []
    node.create_subscription(T.get(topic.type), topic.name, got.append, qos_profile(topic.qos))
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    ex.add_node(sim)
    return node, ex, got


@pytest.mark.ros
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_the_sim_runs_with_use_sim_time(ros_context, mode):
    """`ltdm up sim --set use_sim_time=true` sets it on the sim too: its timers must still fire."""
    sim = _make_sim(
        ros_context, mode=mode, use_sim_time=True, startup_republish=0.05, diagnostics_rate_hz=10.0
    )
    node, ex, got = _listener(ros_context, sim, topics.JOINT_STATES)
    try:
        assert spin_until(ex, lambda: len(got) >= 5, timeout=30.0), f"{mode}: only {len(got)} states"
        if mode == "realtime":
            assert spin_until(ex, lambda: sim.core.plant.time >= 10 * sim.core.plant.dt, timeout=30.0)
        else:
            assert sim.core.plant.time == 0.0  # re-published initial states, no steps
            stamps = {convert.time_to_sec(m.header.stamp) for m in got}
            assert stamps == {0.0}
    finally:
        ex.shutdown()
        node.destroy_node()
        sim.destroy_node()


@pytest.mark.ros
def test_the_stall_check_runs_at_a_fraction_of_the_threshold(ros_context):
    from ltdm_sim.sim_node import STALL_CHECKS

    sim = _make_sim(ros_context, stall_republish=0.5)
    try:
        assert sim._stall_timer.timer_period_ns <= 0.5e9 / STALL_CHECKS
        assert sim._stall_timer.clock.clock_type.name == "STEADY_TIME"
    finally:
        sim.destroy_node()


@pytest.mark.ros
def test_the_sim_reports_a_refused_command_on_diagnostics(ros_context):
    """Over the topics: a command outside the limits is refused and the reason is reported."""
    from ltdm_msgs_py.msgtypes import ros_types
    from ltdm_msgs_py.ros import qos_profile

    sim = _make_sim(ros_context, startup_republish=0.05, diagnostics_rate_hz=10.0, stall_republish=0.0)
    node, ex, diag = _listener(ros_context, sim, topics.DIAGNOSTICS)
    T = ros_types()
    states = []
    node.create_subscription(
        T.get(topics.JOINT_STATES.type),
        topics.JOINT_STATES.name,
        states.append,
        qos_profile(topics.JOINT_STATES.qos),
    )
    pub = node.create_publisher(
        T.get(topics.TENSION_COMMAND.type),
        topics.TENSION_COMMAND.name,
        qos_profile(topics.TENSION_COMMAND.qos),
    )
    try:
        assert spin_until(ex, lambda: node.count_subscribers(topics.TENSION_COMMAND.name) > 0, timeout=30.0)
        pub.publish(convert.tension_command_msg(np.full(15, 1000.0), types=T))
        assert spin_until(ex, lambda: sim.core.rejected == 1, timeout=30.0)
        assert sim.core.commands == 0 and sim.core.plant.time == 0.0

        def reported():
            for d in diag:
                v = convert.diagnostic_array_to_dicts(d)[0]["values"]
                if v["commands_rejected"] == "1" and "1000 N outside [2, 600] N" in v["last_reject_reason"]:
                    return True
            return False

        assert spin_until(ex, reported, timeout=30.0), "the reason is not on /diagnostics"
        # the held command: a valid one afterwards is answered as the first period
        pub.publish(convert.tension_command_msg(LO + 3.0, types=T))
        assert spin_until(ex, lambda: sim.core.commands == 1, timeout=30.0)
        assert sim.core.plant.time == pytest.approx(arm.CONTROL_PERIOD)
    finally:
        ex.shutdown()
        node.destroy_node()
        sim.destroy_node()
