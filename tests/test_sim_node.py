"""The sim node over real rclpy/DDS: lock-step answers, realtime fallback, parameter checks."""

import contextlib
import time

import numpy as np
import pytest
from conftest import spin_until
from ltdm_msgs_py.errors import ParameterError
from ltdm_sim.sim_node import SIM_PARAMS, SimCore, effects_from_params

from ltdm_msgs_py import arm, convert, topics

pytestmark = pytest.mark.ros


class Controller:
    """A test controller node: records everything the sim publishes, sends tension commands."""

    def __init__(self, ctx, executor="single"):
        """``executor``: the kind ``ltdm_msgs_py.ros.make_executor`` takes ("single", "events")."""
        import rclpy
        from ltdm_msgs_py.msgtypes import ros_types
        from ltdm_msgs_py.ros import make_executor, qos_profile

        T = ros_types()
        self.node = rclpy.create_node("test_controller", context=ctx)
        self.joints, self.muscles, self.clock, self.ee, self.diag = [], [], [], [], []
        self.applied, self.measurement = [], []
        for topic, sink in (
            (topics.MEASUREMENT, self.measurement),
            (topics.TENSION_APPLIED, self.applied),
            (topics.JOINT_STATES, self.joints),
            (topics.MUSCLE_STATES, self.muscles),
            (topics.CLOCK, self.clock),
            (topics.EE_MEASURED, self.ee),
            (topics.DIAGNOSTICS, self.diag),
        ):
            self.node.create_subscription(T.get(topic.type), topic.name, sink.append, qos_profile(topic.qos))
        self.pub = self.node.create_publisher(
            T.get(topics.TENSION_COMMAND.type),
            topics.TENSION_COMMAND.name,
            qos_profile(topics.TENSION_COMMAND.qos),
        )
        self.types = T
        self.executor = make_executor(executor, context=ctx)
        self.executor.add_node(self.node)

    def send(self, tension):
        self.pub.publish(convert.tension_command_msg(tension, types=self.types))

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()


def _make_sim(ctx, **overrides):
    from ltdm_sim.sim_node import make_node
    from rclpy.parameter import Parameter

    params = [Parameter(k, value=v) for k, v in overrides.items()]
    return make_node(context=ctx, parameter_overrides=params)


def test_core_without_ros_answers_commands_and_rejects_bad_ones():
    core = SimCore(SIM_PARAMS.validate({}))
    m = core.on_command(np.full(15, 5.0))
    assert m.t == pytest.approx(arm.CONTROL_PERIOD) and core.commands == 1
    assert core.on_command(np.full(14, 5.0)) is None and core.rejected == 1
    assert core.status()["level"] == "WARN"
    core.on_command(np.full(15, 5.0))  # a command taken again: OK, the count stays
    assert core.status()["level"] == "OK" and core.status()["values"]["commands_rejected"] == 1
    eff = effects_from_params(
        SIM_PARAMS.validate({"effects.preset": "prototype", "effects.latency_steps": 0})
    )
    assert eff.latency_steps == 0 and eff.force_lag_tau > 0
    with pytest.raises(ParameterError, match="initial_posture"):
        SimCore(SIM_PARAMS.validate({"initial_posture": [1.5] * 7}))


def test_lockstep_answers_each_command_with_exactly_one_state(ros_context):
    sim = _make_sim(ros_context, startup_republish=0.05, diagnostics_rate_hz=5.0, stall_republish=0.0)
    ctl = Controller(ros_context)
    ctl.executor.add_node(sim)
    try:
        # the initial state is re-published until the controller's first command
        assert spin_until(ctl.executor, lambda: len(ctl.joints) > 0, timeout=30.0), "no initial state"
        assert convert.time_to_sec(ctl.joints[0].header.stamp) == 0.0
        assert spin_until(ctl.executor, lambda: sim.count_subscribers(topics.JOINT_STATES.name) > 0)
        assert spin_until(ctl.executor, lambda: ctl.node.count_subscribers(topics.TENSION_COMMAND.name) > 0)
        n_commands = 25

        def stamps(msgs):
            return [round(convert.time_to_sec(m.header.stamp) / arm.CONTROL_PERIOD) for m in msgs]

        for k in range(1, n_commands + 1):
            cmd = np.array(arm.MIN_TENSION) + 3.0 * k
            ctl.send(cmd)

            def answered(k=k):
                return k in stamps(ctl.joints) and k in stamps(ctl.muscles)

            assert spin_until(ctl.executor, answered, timeout=30.0), f"no answer to command {k}"
            # the tensions the plant stepped with, stamped with the period they acted from
            assert spin_until(ctl.executor, lambda k=k: k - 1 in stamps(ctl.applied), timeout=30.0)
            a = next(m for m in ctl.applied if stamps([m]) == [k - 1])
            np.testing.assert_allclose(a.effort, cmd)
            assert len(a.position) == 0 and list(a.name) == list(arm.MUSCLE_NAMES)
            # one state per command: nothing newer than the k-th period has been published
            assert max(stamps(ctl.joints)) == k and max(stamps(ctl.muscles)) == k
        expected = list(range(1, n_commands + 1))
        assert [s for s in stamps(ctl.joints) if s > 0] == expected
        assert [s for s in stamps(ctl.muscles) if s > 0] == expected
        _, length, _, tension = convert.msg_to_muscles(ctl.muscles[-1])
        np.testing.assert_allclose(tension, cmd)  # ideal plant: measured tension = command
        assert np.isfinite(length).all()
        # MEASUREMENT: one per period too, first of them, and the same values as the three topics
        assert spin_until(ctl.executor, lambda: n_commands in stamps(ctl.measurement), timeout=30.0)
        assert [s for s in stamps(ctl.measurement) if s > 0] == expected
        assert spin_until(ctl.executor, lambda: n_commands in stamps(ctl.ee), timeout=30.0)

        def by_stamp(msgs):
            return {convert.time_to_ns(m.header.stamp): m for m in msgs}

        joints, muscles, hands = by_stamp(ctl.joints), by_stamp(ctl.muscles), by_stamp(ctl.ee)
        measurements = by_stamp(ctl.measurement)
        assert set(measurements) == set(joints) == set(muscles) == set(hands)
        for ns, meas in measurements.items():
            j, mu, ee = joints[ns], muscles[ns], hands[ns]
            assert list(meas.name) == [*arm.JOINT_NAMES, *arm.MUSCLE_NAMES, *arm.HAND_NAMES]
            _, q, dq, ln, vel, ten, hand = convert.msg_to_measurement(meas)
            np.testing.assert_array_equal(q, j.position)
            np.testing.assert_array_equal(dq, j.velocity)
            np.testing.assert_array_equal(ln, mu.position)
            np.testing.assert_array_equal(vel, mu.velocity)
            np.testing.assert_array_equal(ten, mu.effort)
            np.testing.assert_array_equal(hand, convert.point_stamped_to_numpy(ee)[1])
            # what nobody measures is NaN: the joints' torques, the hand's velocity and force
            assert np.isnan(np.asarray(meas.effort)[[*range(7), 22, 23, 24]]).all()
            assert np.isnan(np.asarray(meas.velocity)[22:]).all()
        n_states = len(ctl.joints)
        # /clock follows the state; no extra state appears while no command comes
        final = n_commands * arm.CONTROL_PERIOD

        def clock_done():
            return ctl.clock and convert.clock_to_sec(ctl.clock[-1]) == pytest.approx(final)

        assert spin_until(ctl.executor, clock_done, timeout=30.0), "no /clock for the last period"
        clocks = [convert.clock_to_sec(c) for c in ctl.clock]
        assert all(b > a for a, b in zip(clocks, clocks[1:], strict=False))
        n_diag = len(ctl.diag)
        assert spin_until(ctl.executor, lambda: len(ctl.diag) >= n_diag + 2, timeout=30.0)
        assert len(ctl.joints) == n_states  # two diagnostics periods later: no extra state
        assert sim.core.commands == n_commands and sim.core.plant.time == pytest.approx(n_commands * 1e-3)
        # a malformed command is rejected, not answered, and reported
        before = sim.core.commands
        ctl.pub.publish(convert.float_array_msg(np.ones(3), "muscles", 3, finite=True, types=ctl.types))
        assert spin_until(ctl.executor, lambda: sim.core.rejected == 1, timeout=30.0)
        assert sim.core.commands == before

        def reported():
            return any(
                convert.diagnostic_array_to_dicts(d)[0]["values"]["commands_rejected"] == "1"
                for d in ctl.diag
            )

        assert spin_until(ctl.executor, reported, timeout=30.0), "rejection not in /diagnostics"
        # a command without a layout, as `ros2 topic pub ... "{data: [...]}"` sends it: 15 values
        # are a plain command (it was refused: "expected a 1-D layout, got 0 dims")
        bare = ctl.types.make("std_msgs/msg/Float64MultiArray", data=[float(x) for x in cmd + 1.0])
        ctl.pub.publish(bare)
        assert spin_until(ctl.executor, lambda: sim.core.commands == before + 1, timeout=30.0)
        assert sim.core.rejected == 1
        np.testing.assert_allclose(sim.core.applied, cmd + 1.0)
    finally:
        ctl.close()
        sim.destroy_node()


def test_parameters_are_checked_and_payload_may_change(ros_context):
    from rclpy.parameter import Parameter

    sim = _make_sim(ros_context)
    try:
        res = sim.set_parameters([Parameter("payload", value=-1.0)])[0]
        assert not res.successful and "payload" in res.reason
        res = sim.set_parameters([Parameter("payload", value=0.5)])[0]
        assert res.successful and sim.core.plant.payload == 0.5
        res = sim.set_parameters([Parameter("period", value=0.002)])[0]
        assert not res.successful and sim.core.plant.dt == arm.CONTROL_PERIOD
        res = sim.set_parameters([Parameter("mode", value="realtime")])[0]
        assert not res.successful
        # the timers' periods are set at start: a change would be accepted and do nothing
        for name in (
            "diagnostics_rate_hz",
            "startup_republish",
            "stall_republish",
            "command_timeout",  # the deprecated aliases: at start-up only
            "diagnostics_period",
        ):
            res = sim.set_parameters([Parameter(name, value=5.0)])[0]
            assert not res.successful and "read-only" in res.reason, (name, res.reason)
        res = sim.set_parameters([Parameter("command_timeout_s", value=0.2)])[0]
        assert res.successful and sim.core.values["command_timeout_s"] == 0.2
    finally:
        sim.destroy_node()
    with pytest.raises(ParameterError, match="mode"):
        _make_sim(ros_context, mode="bogus")
    with pytest.raises(ParameterError, match="payload: expected a number"):
        _make_sim(ros_context, payload="heavy")


def test_integer_overrides_of_double_parameters_start_the_sim(ros_context):
    """A parameter file's ``payload: 1`` (an INTEGER to rclpy) means 1.0 kg, as it does to ``ltdm run``."""
    from rclpy.parameter import Parameter

    sim = _make_sim(ros_context, payload=1, substeps=2.0, command_timeout_s=1)
    try:
        assert sim.core.plant.payload == 1.0
        assert sim.get_parameter("payload").type_ is Parameter.Type.DOUBLE
        assert sim.get_parameter("substeps").value == 2
        assert sim.get_parameter("substeps").type_ is Parameter.Type.INTEGER
        assert sim.core.values["command_timeout_s"] == 1.0
    finally:
        sim.destroy_node()
    with pytest.raises(ParameterError, match="period"):
        _make_sim(ros_context, period=5.0)


def test_realtime_applies_the_latest_command_and_falls_back_to_pretension(ros_context):
    sim = _make_sim(ros_context, mode="realtime", period=0.01, substeps=20, command_timeout_s=0.2)
    ctl = Controller(ros_context)
    ctl.executor.add_node(sim)

    def last_tension():
        return convert.msg_to_muscles(ctl.muscles[-1])[3] if ctl.muscles else None

    try:
        assert spin_until(ctl.executor, lambda: len(ctl.muscles) >= 5, timeout=30.0)
        np.testing.assert_allclose(last_tension(), arm.MIN_TENSION)
        assert not ctl.clock  # no /clock in realtime mode
        cmd = np.array(arm.MIN_TENSION) + 20.0

        def applied():
            ctl.send(cmd)
            return np.allclose(last_tension(), cmd)

        assert spin_until(ctl.executor, applied, timeout=30.0), "command never applied"
        assert any(np.allclose(m.effort, cmd) for m in ctl.applied), "tension_applied never said so"
        # stop commanding: the watchdog returns to the pretension
        assert spin_until(ctl.executor, lambda: np.allclose(last_tension(), arm.MIN_TENSION), timeout=30.0), (
            "no fallback to pretension"
        )
        assert sim.core.timeouts >= 1
        assert spin_until(ctl.executor, lambda: np.allclose(ctl.applied[-1].effort, arm.MIN_TENSION), 30.0)
        stamps = [convert.time_to_sec(m.header.stamp) for m in ctl.joints]
        assert all(b > a for a, b in zip(stamps, stamps[1:], strict=False))
    finally:
        ctl.close()
        sim.destroy_node()


@contextlib.contextmanager
def _lockstep_pair(ros_context):
    """A lock-step sim (start-up re-publish 0.05 s, stall re-publish 0.2 s) and a test
    controller on one executor, once the first state came and the command topic matched."""
    sim = _make_sim(ros_context, startup_republish=0.05, stall_republish=0.2)
    ctl = Controller(ros_context)
    ctl.executor.add_node(sim)
    try:
        assert spin_until(ctl.executor, lambda: len(ctl.joints) > 0, timeout=30.0)
        assert spin_until(ctl.executor, lambda: ctl.node.count_subscribers(topics.TENSION_COMMAND.name) > 0)
        yield sim, ctl
    finally:
        ctl.close()
        sim.destroy_node()


def test_lockstep_republishes_the_latest_state_after_a_stall(ros_context):
    """A controller that restarts (or a lost message) finds the latest state again, same stamp."""
    with _lockstep_pair(ros_context) as (sim, ctl):
        ctl.send(np.array(arm.MIN_TENSION) + 5.0)
        first = arm.CONTROL_PERIOD

        def stamps():
            return [convert.time_to_sec(m.header.stamp) for m in ctl.joints]

        assert spin_until(ctl.executor, lambda: first in stamps(), timeout=30.0)
        n = stamps().count(first)
        # no command now: the same state comes again, and the sim does not advance
        assert spin_until(ctl.executor, lambda: stamps().count(first) > n, timeout=30.0)
        assert max(stamps()) == first and sim.core.commands == 1


def test_a_refused_first_command_does_not_end_the_initial_states_re_publish(ros_context):
    """A command the sim refuses (a stray `ros2 topic pub` of 0 N) before any valid one: the
    initial state is still re-published, so a controller that starts later gets a state to
    answer (it ended the re-publish, and nothing was published until a valid command)."""
    with _lockstep_pair(ros_context) as (sim, ctl):
        ctl.send(np.zeros(arm.N_MUSCLES))  # below the pretension: refused
        assert spin_until(ctl.executor, lambda: sim.core.rejected == 1, timeout=30.0)
        n = len(ctl.joints)
        assert spin_until(ctl.executor, lambda: len(ctl.joints) >= n + 3, timeout=30.0), "none re-published"
        assert sim.core.commands == 0 and sim._startup is not None
        ctl.send(np.array(arm.MIN_TENSION) + 5.0)  # the first valid one ends it
        assert spin_until(ctl.executor, lambda: sim.core.commands == 1 and sim._startup is None, timeout=30.0)


def test_realtime_refuses_a_command_time_out_shorter_than_two_periods(ros_context):
    """Realtime: at ``period`` >= ``command_timeout_s`` every answer is stale at the next step
    (the pretension, every period): refused at start and at run time, as the driver refuses it."""
    from rclpy.parameter import Parameter

    with pytest.raises(ParameterError, match="command_timeout_s=0.05: shorter than 2 periods"):
        SimCore(SIM_PARAMS.validate({"mode": "realtime", "period": 0.05, "substeps": 50}))
    SimCore(SIM_PARAMS.validate({"mode": "lockstep", "period": 0.05, "substeps": 50}))  # waits: fine
    sim = _make_sim(ros_context, mode="realtime", period=0.01, substeps=10)
    try:
        res = sim.set_parameters([Parameter("command_timeout_s", value=0.015)])[0]
        assert not res.successful and "shorter than 2 periods" in res.reason, res.reason
        assert sim.core.values["command_timeout_s"] == 0.05
        # refused with a payload in the same (atomic) change: the payload is not applied either
        both = [Parameter("payload", value=0.5), Parameter("command_timeout_s", value=0.015)]
        assert not sim.set_parameters_atomically(both).successful
        assert sim.core.values["payload"] == 0.0 and sim.get_parameter("payload").value == 0.0
        assert sim.set_parameters([Parameter("command_timeout_s", value=0.02)])[0].successful
        assert sim.core.values["command_timeout_s"] == 0.02
    finally:
        sim.destroy_node()


def test_realtime_time_starts_at_the_first_spin_not_at_construction(ros_context):
    """A realtime sim built some time before it is spun (a launch building other nodes first)
    did not stall: its clock starts at its first tick, so that wait is no overrun, no skipped
    periods and no lag on /diagnostics."""
    from rclpy.executors import SingleThreadedExecutor

    sim = _make_sim(ros_context, mode="realtime")
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(sim)
    try:
        time.sleep(0.3)  # the delay under test (built, not yet spun)
        assert spin_until(ex, lambda: sim.core.plant.time >= 0.1, timeout=30.0)
        # (a loaded machine may make a real stall of a few periods; the wait was 300)
        assert sim.core.skipped_periods < 100, sim.core.status()
    finally:
        ex.shutdown()
        sim.destroy_node()


def test_realtime_counts_a_stale_pretension_as_the_driver_does():
    """A latched command that goes stale while enabled counts one time-out whatever it was (the
    pretension too: the driver counts it), and once, not every period after."""
    core = SimCore(SIM_PARAMS.validate({"mode": "realtime"}))
    timeout = core.values["command_timeout_s"]
    for cmd in (np.array(arm.MIN_TENSION), np.array(arm.MIN_TENSION) + 10.0):
        before = core.timeouts
        assert core.latch(cmd, 10.0)
        for k in range(1, 100):
            core.tick(10.0 + k * timeout / 10)
        assert core.timeouts == before + 1


def test_realtime_a_stale_command_with_a_local_term_steps_exactly_the_pretension():
    """Realtime, as the driver's command watchdog: a latched command with a local term that goes
    stale is replaced by the pretension, its local term dropped with it; kept, the sim would go
    on applying the term's sustained tension corrected by its stiffness (not the pretension)
    for as long as the controller stays silent."""
    from ltdm_msgs_py import command

    core = SimCore(SIM_PARAMS.validate({"mode": "realtime"}))
    timeout = core.values["command_timeout_s"]
    lo = np.array(arm.MIN_TENSION)
    l0 = np.array(core.measurement.muscle_length) - 4e-3  # 4 mm shorter than measured: +20 N
    local = command.LocalTerm(np.full(15, 5000.0), l0, lo + 10.0)
    assert core.latch(lo + 10.0, 10.0, local)
    core.tick(10.0)
    core.tick(10.0 + timeout / 2)  # in time: the sustained tension and its stiffness
    assert np.all(core.applied > lo + 20.0), core.applied - lo
    for k in range(1, 20):  # stale: the pretension, exactly, every period after
        core.tick(10.0 + timeout * (1.0 + k / 10))
        np.testing.assert_array_equal(core.applied, lo)
    assert core.timeouts == 1 and core.state == "enabled"


def test_core_has_the_drivers_states_and_steps_the_pretension_unless_enabled():
    core = SimCore(SIM_PARAMS.validate({}))
    high = np.array(arm.MIN_TENSION) + 20.0
    assert core.state == "enabled" and np.allclose(core.on_command(high).tension, high)
    assert core.estop("operator") and core.state == "estop" and core.status()["level"] == "ERROR"
    m = core.on_command(high)  # lock-step: time goes on, with the pretension
    assert m is not None and np.allclose(core.applied, arm.MIN_TENSION) and core.commands == 2
    assert core.enable(True) == (False, "cannot enable in state estop (operator)")
    assert core.reset_estop() == (True, "e-stop reset; state connected") and core.state == "connected"
    core.on_command(high)
    assert np.allclose(core.applied, arm.MIN_TENSION)  # disabled until enabled, as the driver
    assert core.enable(True) == (True, "enabled")
    core.on_command(high)
    assert np.allclose(core.applied, high)
    assert core.enable(False) == (True, "disabled") and core.state == "connected"
    waiting = SimCore(SIM_PARAMS.validate({"start_enabled": False}))
    waiting.on_command(high)
    assert waiting.state == "connected" and np.allclose(waiting.applied, arm.MIN_TENSION)


def test_the_sim_takes_the_drivers_estop_topic_and_services(ros_context):
    """The operator's e-stop works on the sim as on the driver: same topic, services, state topic."""
    from ltdm_msgs_py.ros import qos_profile
    from std_msgs.msg import Bool, String
    from std_srvs.srv import SetBool, Trigger

    sim = _make_sim(ros_context, startup_republish=0.05, stall_republish=0.0)
    ctl = Controller(ros_context)
    ctl.executor.add_node(sim)
    states = []
    ctl.node.create_subscription(
        String,
        topics.DRIVER_STATE.name,
        lambda m: states.append(m.data),
        qos_profile(topics.DRIVER_STATE.qos),
    )
    estop_pub = ctl.node.create_publisher(Bool, topics.ESTOP.name, qos_profile(topics.ESTOP.qos))
    reset = ctl.node.create_client(Trigger, topics.SRV_RESET_ESTOP[0])
    enable = ctl.node.create_client(SetBool, topics.SRV_ENABLE[0])

    def call(client, request):
        assert client.wait_for_service(timeout_sec=30.0)
        future = client.call_async(request)
        assert spin_until(ctl.executor, future.done, timeout=30.0)
        return future.result()

    try:
        assert spin_until(ctl.executor, lambda: states and states[-1] == "enabled", timeout=30.0), states
        assert spin_until(ctl.executor, lambda: ctl.node.count_subscribers(topics.ESTOP.name) > 0)
        estop_pub.publish(Bool(data=True))
        assert spin_until(ctl.executor, lambda: states[-1] == "estop", timeout=30.0), states
        res = call(enable, SetBool.Request(data=True))
        assert not res.success and "estop" in res.message
        res = call(reset, Trigger.Request())
        assert res.success and sim.core.state == "connected"
        res = call(enable, SetBool.Request(data=True))
        assert res.success and res.message == "enabled"
        assert spin_until(ctl.executor, lambda: states[-1] == "enabled", timeout=30.0), states
    finally:
        ctl.close()
        sim.destroy_node()


def test_the_sims_estop_topic_ignores_false_and_latches_on_true(ros_context):
    """/ltdm/estop carries a Bool: only ``data=True`` is an e-stop. A ``False`` (a panel that
    publishes its button's state, released) leaves the sim enabled; a ``True`` after it then
    e-stops, so the subscription did take the ``False``."""
    from ltdm_msgs_py.ros import qos_profile
    from std_msgs.msg import Bool, String
    from std_srvs.srv import SetBool

    sim = _make_sim(ros_context, startup_republish=0.05, stall_republish=0.0)
    ctl = Controller(ros_context)
    ctl.executor.add_node(sim)
    states, heard = [], []
    ctl.node.create_subscription(
        String,
        topics.DRIVER_STATE.name,
        lambda m: states.append(m.data),
        qos_profile(topics.DRIVER_STATE.qos),
    )
    qos = qos_profile(topics.ESTOP.qos)
    ctl.node.create_subscription(Bool, topics.ESTOP.name, lambda m: heard.append(m.data), qos)
    estop_pub = ctl.node.create_publisher(Bool, topics.ESTOP.name, qos)
    enable = ctl.node.create_client(SetBool, topics.SRV_ENABLE[0])
    try:
        assert spin_until(ctl.executor, lambda: states and states[-1] == "enabled", timeout=30.0), states
        assert spin_until(ctl.executor, lambda: ctl.node.count_subscribers(topics.ESTOP.name) > 1)
        estop_pub.publish(Bool(data=False))
        assert spin_until(ctl.executor, lambda: heard == [False], timeout=30.0), heard
        # a round trip through the sim's executor after the False was delivered: taken by now
        assert enable.wait_for_service(timeout_sec=30.0)
        future = enable.call_async(SetBool.Request(data=True))
        assert spin_until(ctl.executor, future.done, timeout=30.0)
        assert future.result().success, future.result().message
        assert sim.core.state == "enabled" and "estop" not in states, states
        estop_pub.publish(Bool(data=True))
        assert spin_until(ctl.executor, lambda: states[-1] == "estop", timeout=30.0), states
        assert sim.core.state == "estop"
    finally:
        ctl.close()
        sim.destroy_node()


def test_a_diverged_simulation_faults_instead_of_killing_the_node_and_resets():
    """MuJoCo's divergence (here: NaN velocities put into the real model's state) raised out of
    the ROS callback and ended the node; now the sim goes to FAULT, answers each command with
    the last finite state held (time going on, the pretension applied), and reset_estop puts
    the arm back at its initial posture, time going on."""
    core = SimCore(SIM_PARAMS.validate({}))
    cmd = np.array(arm.MIN_TENSION) + 5.0
    for _ in range(3):
        last = core.on_command(cmd)
    t = core.measurement.t
    core.plant.data.qvel[:] = np.nan
    held = core.on_command(cmd)
    assert core.state == "fault" and held is not None and held.t == pytest.approx(t + arm.CONTROL_PERIOD)
    np.testing.assert_array_equal(held.q, last.q)  # the last finite state, held
    assert "diverged" in core.fault_reason and core.status()["level"] == "ERROR"
    n, r = core.commands, core.rejected
    again = core.on_command(cmd)  # answered, counted as submitted (the driver counts it), not applied
    assert again.t == pytest.approx(t + 2 * arm.CONTROL_PERIOD) and core.commands == n + 1
    assert core.rejected == r and np.array_equal(core.applied, arm.MIN_TENSION)
    assert core.reset_estop() == (True, "fault reset") and core.state == "connected"
    assert core.measurement.t > again.t and np.allclose(
        core.measurement.q, SIM_PARAMS.validate({})["initial_posture"]
    )
    assert core.enable(True)[0]
    m = core.on_command(cmd)
    assert m is not None and np.isfinite(m.q).all() and m.t > again.t and core.state == "enabled"


def test_core_is_paced_only_in_a_lockstep_phase_that_moves_nothing():
    from ltdm_sim.sim_node import PACE_CATCH_UP

    core = SimCore(SIM_PARAMS.validate({}))
    dt = core.plant.dt
    assert core.take_step(0.0) and core.take_step(0.0)  # unpaced: every command at once
    assert core.follow_experiment("done 1", 100.0)
    # paced: sim time at most one period ahead of the wall clock since "done" came
    assert core.take_step(100.0) and not core.take_step(100.0)
    assert not core.take_step(100.0 + 0.5 * dt) and core.take_step(100.0 + 1.5 * dt)
    assert [core.take_step(100.0 + 4.5 * dt) for _ in range(5)] == [True] * 3 + [False] * 2
    assert core.follow_experiment("paused 1", 200.0)  # still paced: its count goes on
    assert [core.take_step(100.0 + 5.5 * dt) for _ in range(2)] == [True, False]
    # a stall: no more than PACE_CATCH_UP periods are made up at full speed
    late = [core.take_step(100.0 + 1000.5 * dt) for _ in range(PACE_CATCH_UP + 2)]
    assert late == [True] * PACE_CATCH_UP + [False] * 2
    assert not core.follow_experiment("running 2", 300.0) and core.take_step(300.0) and core.take_step(300.0)
    for text, paced in (
        ("idle", True),
        ("paused 1", True),
        ("done 2", True),
        ("stopped 0", True),
        ("returning 3", False),
        ("running 0", False),
        ("warming up", False),  # another controller's words: as fast as commands come
        ("", False),
    ):
        assert core.follow_experiment(text, 0.0) is paced and core.paced is paced, text
    core.follow_experiment("done 2", 0.0)
    assert core.status()["values"]["paced"] == "true"
    assert not SimCore(SIM_PARAMS.validate({"idle_real_time": False})).follow_experiment("done 2", 0.0)
    realtime = SimCore(SIM_PARAMS.validate({"mode": "realtime"}))
    assert not realtime.follow_experiment("done 2", 0.0) and "paced" not in realtime.status()["values"]


@pytest.mark.parametrize("executor", ["single", "events"])
def test_lockstep_runs_at_most_at_real_time_while_no_trial_moves_the_arm(ros_context, executor):
    """A controller that answers every state (as controller_node does, holding the pretension
    after its experiment): once its experiment state says "done", sim time runs no faster than
    the wall clock (it took a core, as fast as the answers came); "running" again, as fast as
    they come. The steps are the same throughout: every state is the ROS-free core's
    for the same commands."""

    from ltdm_msgs_py.msgtypes import ros_types
    from ltdm_msgs_py.ros import qos_profile
    from ltdm_sim.sim_node import PACE_CATCH_UP

    T = ros_types()
    sim = _make_sim(ros_context, startup_republish=0.05, stall_republish=0.0)
    ctl = Controller(ros_context, executor)
    ctl.executor.add_node(sim)
    state_pub = ctl.node.create_publisher(
        T.get(topics.EXPERIMENT_STATE.type),
        topics.EXPERIMENT_STATE.name,
        qos_profile(topics.EXPERIMENT_STATE.qos),
    )
    sent, seen = [], []  # the commands in order; (wall s, sim s) of each state
    answering = [False]

    def answer(msg):
        seen.append((time.monotonic(), convert.time_to_sec(msg.header.stamp), np.array(msg.position)))
        if answering[0]:
            k = len(sent)
            cmd = np.array(arm.MIN_TENSION) + 2.0 + np.sin(0.01 * k + np.arange(15))
            sent.append(cmd)
            ctl.send(cmd)

    ctl.node.create_subscription(
        T.get(topics.JOINT_STATES.type),
        topics.JOINT_STATES.name,
        answer,
        qos_profile(topics.JOINT_STATES.qos),
    )

    def say(text, paced):
        state_pub.publish(convert.string_msg(text, T))
        assert spin_until(ctl.executor, lambda: sim.core.paced is paced, timeout=30.0), text

    def run(n):
        start = len(sent)
        assert spin_until(ctl.executor, lambda: len(sent) >= start + n, timeout=60.0), (len(sent), start)
        return len(seen)

    try:
        assert spin_until(ctl.executor, lambda: sim.count_subscribers(topics.JOINT_STATES.name) > 0)
        assert spin_until(ctl.executor, lambda: ctl.node.count_subscribers(topics.TENSION_COMMAND.name) > 0)
        assert spin_until(ctl.executor, lambda: sim.count_subscribers(topics.EXPERIMENT_STATE.name) > 0)
        say("running 0", False)
        answering[0] = True
        assert spin_until(ctl.executor, lambda: len(sent) > 0, timeout=30.0), "no initial state"
        run(100)
        say("done 1", True)
        first = run(20)  # whatever was under way when "done" arrived has been stepped
        last = run(300)
        (w0, s0, _), (w1, s1, _) = seen[first], seen[last - 1]
        # sim time no further than the wall clock (a loaded machine only makes it slower): at
        # the state observed first it may be behind by up to PACE_CATCH_UP periods
        slack = (PACE_CATCH_UP + 1.5) * arm.CONTROL_PERIOD
        assert s1 - s0 <= (w1 - w0) + slack, (s1 - s0, w1 - w0)
        assert s1 - s0 >= 250 * arm.CONTROL_PERIOD  # and it went on stepping, one per command
        say("running 1", False)
        run(100)
        answering[0] = False
        n = len(sent)
        assert spin_until(
            ctl.executor, lambda: seen[-1][1] == pytest.approx(n * arm.CONTROL_PERIOD), timeout=30.0
        )
        assert sim.core.commands == n
    finally:
        ctl.close()
        sim.destroy_node()
    # the same steps, paced or not: the ROS-free core's states for the same commands
    stamps = [t for _, t, _ in seen]
    assert stamps == sorted(set(stamps)) and len(stamps) == len(sent) + 1, "one state per command, in order"
    core = SimCore(SIM_PARAMS.validate({}))
    expected = [core.measurement] + [core.on_command(c) for c in sent]
    assert [round(t * 1e9) for t in stamps] == [convert.ns_from_sec(m.t) for m in expected]
    for (_, _, q), m in zip(seen, expected, strict=True):
        assert np.array_equal(q, m.q)


def test_commands_faster_than_the_paced_sim_steps_do_not_queue_up(ros_context):
    """Paced (no trial moves the arm), a publisher faster than real time (a second controller)
    filled a queue without bound: the last command reached the plant over a second late. At
    most PACE_CATCH_UP wait; older ones are dropped, counted and said; the newest is stepped."""
    from ltdm_sim.sim_node import PACE_CATCH_UP

    sim = _make_sim(ros_context, startup_republish=0.05, stall_republish=0.0)
    try:
        sim.core.follow_experiment("done 3", time.monotonic())
        assert sim.core.paced
        writer = convert.CdrWriter.tension_command()
        commands = [np.array(arm.MIN_TENSION) + 1.0 + 0.01 * k for k in range(5 * PACE_CATCH_UP)]
        for c in commands:  # as the subscription hands them over, back to back
            sim._on_command(writer.fill(c))
        # the first is stepped at once, and any other while the wall clock has begun a period
        # for it (a slow first publish: more than one); from the first held on, all wait
        stepped = sim.core.commands
        assert 1 <= stepped and len(sim._pending) == PACE_CATCH_UP
        assert sim.core.paced_dropped == len(commands) - stepped - PACE_CATCH_UP
        assert sim.core.paced_dropped >= len(commands) // 2  # a burst does not queue up
        assert sim.core.status()["values"]["paced_dropped"] == sim.core.paced_dropped
        deadline = time.monotonic() + 30.0
        while sim._pending and time.monotonic() < deadline:  # the pace timer's work, by hand
            sim._on_pace()
            time.sleep(0.001)
        assert not sim._pending
        np.testing.assert_allclose(sim.core.applied, commands[-1])  # the newest one last
    finally:
        sim.destroy_node()
