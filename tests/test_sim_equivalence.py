"""The sim answers as the driver does where a controller could tell them apart (second review).

Enable refused in FAULT with the driver's words; a fault's plant reset on whichever reset leaves
it (also through an e-stop); in FAULT both modes go on answering with the held last finite
state and the pretension applied, as the driver goes on publishing; the e-stop reset's wording;
the driver's parameter names (the old ones deprecated aliases); the driver's /diagnostics key
names and message form. The driver's side is the real ``DriverCore`` (ROS-free; no socket is
opened before ``open()``) and, over DDS, the real ``DriverNode`` on the hub emulator.
"""

import numpy as np
import pytest
from conftest import spin_until
from ltdm_msgs_py.errors import ParameterError
from ltdm_sim.sim_node import SIM_PARAMS, SimCore

from ltdm_msgs_py import arm, convert, topics

LO = np.array(arm.MIN_TENSION)
CMD = LO + 5.0
DT = arm.CONTROL_PERIOD


def _diverge(core: SimCore, mode_step) -> None:
    """Break the real MuJoCo state (NaN velocities): the next period diverges."""
    core.plant.data.qvel[:] = np.nan
    mode_step()


def _driver():
    from ltdm_driver.core import DriverCore

    return DriverCore()


# -- ROS-free: the sim's core against the driver's core ---------------------------------------------


def test_enable_is_refused_in_fault_and_estop_with_the_drivers_words():
    sim = SimCore(SIM_PARAMS.validate({}))
    sim.on_command(CMD)
    _diverge(sim, lambda: sim.on_command(CMD))
    assert sim.state == "fault"
    drv = _driver()
    drv.safety.fault(sim.fault_reason, 0.0)  # the driver in FAULT for the same reason
    assert sim.enable(True) == drv.enable(True, now=0.0)
    assert sim.enable(True) == (False, f"cannot enable in state fault ({sim.fault_reason})")
    assert sim.enable(False) == drv.enable(False, now=0.0) == (True, "not enabled (fault)")
    assert sim.state == "fault"  # refused: no state change
    sim.estop("e-stop service")
    drv.estop("e-stop service", now=0.0)
    assert sim.enable(True) == drv.enable(True, now=0.0)
    assert sim.enable(True) == (False, "cannot enable in state estop (e-stop service)")
    assert sim.fault_reason == drv.safety.fault_reason == "e-stop service"


def test_the_sim_counts_and_reports_under_the_drivers_diagnostics_names():
    sim = SimCore(SIM_PARAMS.validate({"mode": "realtime"}))
    drv_keys = set(_driver().stats())
    common = {
        "state",
        "fault_reason",
        "commands_submitted",
        "commands_rejected",
        "command_timeouts",
        "last_reject_reason",
        "last_error",
    }
    assert common <= drv_keys, common - drv_keys
    values = sim.status()["values"]
    assert common <= set(values), common - set(values)
    assert not {"commands", "rejected", "timeouts", "state_reason"} & set(values)
    assert sim.status()["message"] == "enabled" and values["fault_reason"] == ""
    sim.latch(CMD, 0.0)
    sim.latch(np.full(15, 1000.0), 0.0)
    sim.tick(1.0)  # the command went stale while enabled: one time-out, as the driver counts it
    values = sim.status()["values"]
    assert (values["commands_submitted"], values["commands_rejected"], values["command_timeouts"]) == (
        1,
        1,
        1,
    )
    sim.estop("e-stop topic")
    status = sim.status()
    assert status["message"] == "estop: e-stop topic" and status["level"] == "ERROR"
    assert status["values"]["fault_reason"] == "e-stop topic"
    # no time-out counted outside ENABLED (the driver's watchdog counts only there)
    sim.latch(CMD, 2.0)
    sim.tick(3.0)
    assert sim.status()["values"]["command_timeouts"] == 1


def test_a_fault_then_an_estop_then_its_reset_leaves_a_plant_that_runs():
    """fault -> estop -> reset_estop gave 'connected' on a still diverged plant: enabling then
    faulted again at the first step. The reset that leaves the fault resets the plant."""
    sim = SimCore(SIM_PARAMS.validate({}))
    for _ in range(3):
        sim.on_command(CMD)
    _diverge(sim, lambda: sim.on_command(CMD))
    fault_reason = sim.fault_reason
    assert sim.state == "fault" and "diverged" in fault_reason
    assert sim.estop("operator") and sim.state == "estop" and sim.diverged
    held = sim.on_command(CMD)  # still held: the e-stop does not un-diverge it
    assert held is not None and np.array_equal(sim.applied, LO)
    ok, message = sim.reset_estop()
    assert ok and sim.state == "connected" and not sim.diverged
    assert message == "e-stop reset; the arm back at its initial posture (it had diverged); state connected"
    np.testing.assert_allclose(sim.measurement.q, SIM_PARAMS.validate({})["initial_posture"])
    assert sim.measurement.t > held.t  # time goes on
    assert sim.enable(True) == (True, "enabled")
    last = held
    for _ in range(50):
        m = sim.on_command(CMD)
        assert m.t > last.t and np.isfinite(m.q).all()
        last = m
    assert sim.state == "enabled" and np.array_equal(sim.applied, CMD)


def test_a_divergence_during_an_estop_stays_estop_and_its_reset_resets_the_plant():
    """The driver's e-stop outranks a fault (Supervisor.fault): the sim's too."""
    sim = SimCore(SIM_PARAMS.validate({}))
    sim.on_command(CMD)
    sim.estop("operator")
    _diverge(sim, lambda: sim.on_command(CMD))
    assert sim.state == "estop" and sim.fault_reason == "operator" and "diverged" in sim.diverged
    assert sim.reset_estop()[1].endswith("(it had diverged); state connected")
    assert sim.enable(True)[0] and np.isfinite(sim.on_command(CMD).q).all() and sim.state == "enabled"
    # a plain e-stop reset says what it did and where the sim is now
    sim.estop("operator")
    assert sim.reset_estop() == (True, "e-stop reset; state connected")
    assert sim.reset_estop() == (True, "nothing to reset (connected)")


def test_in_fault_both_modes_answer_alike_with_the_held_state_and_the_pretension():
    """Lock-step refused every command in FAULT and published nothing while realtime's latch
    took them: now both take a valid command (counted, as the driver counts it), neither
    applies it, and each period is the last finite state held, time going on."""
    lock = SimCore(SIM_PARAMS.validate({}))
    rt = SimCore(SIM_PARAMS.validate({"mode": "realtime", "command_timeout_s": 10.0}))
    lock.on_command(CMD)
    rt.latch(CMD, 0.0)
    finite = {"lock": lock.measurement, "rt": rt.tick(0.0)}
    _diverge(lock, lambda: lock.on_command(CMD))
    _diverge(rt, lambda: rt.tick(0.0))
    for name, core, answer in (
        ("lock", lock, lambda c: lock.on_command(c)),
        ("rt", rt, lambda c: rt.tick(0.0) if rt.latch(c, 0.0) else None),
    ):
        assert core.state == "fault", name
        t = core.measurement.t
        n, r = core.commands, core.rejected
        for k in range(1, 4):
            m = answer(CMD + k)
            assert m is not None and m.t == pytest.approx(t + k * DT), name
            np.testing.assert_array_equal(m.q, finite[name].q)
            np.testing.assert_array_equal(m.muscle_length, finite[name].muscle_length)
            np.testing.assert_array_equal(core.applied, LO)
            assert core.applied_t == pytest.approx(t + (k - 1) * DT)
        assert core.commands == n + 3 and core.rejected == r, name
        assert answer(np.full(15, 1000.0)) is None and core.rejected == r + 1, name  # checked as ever
        assert core.plant.time == pytest.approx(core.measurement.t)
        assert core.status()["values"]["sim_time_s"] == f"{core.measurement.t:.6f}"


def test_the_drivers_parameter_names_and_the_old_ones_as_deprecated_aliases():
    from ltdm_driver.params import DRIVER_PARAMS

    for name in ("command_timeout_s", "diagnostics_rate_hz"):
        assert name in SIM_PARAMS.by_name and name in DRIVER_PARAMS.by_name
        assert "(s" in SIM_PARAMS[name].description or "(Hz" in SIM_PARAMS[name].description
    core = SimCore(SIM_PARAMS.validate({"command_timeout": 0.2, "diagnostics_period": 0.25}))
    assert core.values["command_timeout_s"] == 0.2 and core.values["diagnostics_rate_hz"] == 4.0
    assert core.values["command_timeout"] == 0.0 and core.values["diagnostics_period"] == 0.0
    assert len(core.deprecations) == 2
    assert "command_timeout is deprecated: use command_timeout_s" in core.deprecations[0]
    assert "diagnostics_period is deprecated: use diagnostics_rate_hz" in core.deprecations[1]
    assert SimCore(SIM_PARAMS.validate({})).deprecations == []
    same = SimCore(SIM_PARAMS.validate({"command_timeout": 0.2, "command_timeout_s": 0.2}))
    assert same.values["command_timeout_s"] == 0.2
    with pytest.raises(ParameterError, match="disagree: set command_timeout_s only"):
        SimCore(SIM_PARAMS.validate({"command_timeout": 0.2, "command_timeout_s": 0.3}))
    # every period the alias ever took (up to 60 s) still maps onto a rate the new name takes
    for period in (20.0, 60.0):
        slow = SimCore(SIM_PARAMS.validate({"diagnostics_period": period}))
        assert slow.values["diagnostics_rate_hz"] == pytest.approx(1.0 / period)
    with pytest.raises(ParameterError, match="diagnostics_period: 61.0 is above the maximum 60.0"):
        SIM_PARAMS.validate({"diagnostics_period": 61.0})


# -- over rclpy/DDS -------------------------------------------------------------------------------------


def _make_sim(ctx, **overrides):
    from ltdm_sim.sim_node import make_node
    from rclpy.parameter import Parameter

    return make_node(context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])


class Peer:
    """A controller's view: the states, tension_applied, driver state and diagnostics; commands."""

    def __init__(self, ctx, *nodes):
        import rclpy
        from ltdm_msgs_py.msgtypes import ros_types
        from ltdm_msgs_py.ros import qos_profile
        from rclpy.executors import SingleThreadedExecutor
        from std_msgs.msg import Bool
        from std_srvs.srv import SetBool, Trigger

        T = self.types = ros_types()
        self.node = rclpy.create_node("test_sim_equivalence", context=ctx)
        self.joints, self.applied, self.diag, self.state = [], [], [], []
        for topic, sink in (
            (topics.JOINT_STATES, self.joints),
            (topics.TENSION_APPLIED, self.applied),
            (topics.DIAGNOSTICS, self.diag),
        ):
            self.node.create_subscription(T.get(topic.type), topic.name, sink.append, qos_profile(topic.qos))
        self.node.create_subscription(
            T.get(topics.DRIVER_STATE.type),
            topics.DRIVER_STATE.name,
            lambda m: self.state.append(m.data),
            qos_profile(topics.DRIVER_STATE.qos),
        )
        self.pub = self.node.create_publisher(
            T.get(topics.TENSION_COMMAND.type),
            topics.TENSION_COMMAND.name,
            qos_profile(topics.TENSION_COMMAND.qos),
        )
        self.estop_pub = self.node.create_publisher(Bool, topics.ESTOP.name, qos_profile(topics.ESTOP.qos))
        self.enable = self.node.create_client(SetBool, topics.SRV_ENABLE[0])
        self.reset = self.node.create_client(Trigger, topics.SRV_RESET_ESTOP[0])
        self.ex = SingleThreadedExecutor(context=ctx)
        self.ex.add_node(self.node)
        for n in nodes:
            self.ex.add_node(n)
        self._answered = -1

    def send(self, tension):
        self.pub.publish(convert.tension_command_msg(tension, types=self.types))

    def stamps(self, msgs=None):
        return [convert.time_to_sec(m.header.stamp) for m in (self.joints if msgs is None else msgs)]

    def loop_until(self, pred, tension, timeout=30.0):
        """Spin, answering each new state with ``tension`` (a lock-step controller), until ``pred()``."""

        def step():
            if self.joints:
                ns = convert.time_to_ns(self.joints[-1].header.stamp)
                if ns > self._answered:
                    self._answered = ns
                    self.send(tension)
            return pred()

        return spin_until(self.ex, step, timeout=timeout)

    def call(self, client, request):
        assert client.wait_for_service(timeout_sec=30.0)
        future = client.call_async(request)
        assert spin_until(self.ex, future.done, timeout=30.0)
        return future.result()

    def statuses(self, name):
        return [s for d in self.diag for s in convert.diagnostic_array_to_dicts(d) if s["name"] == name]

    def close(self):
        self.ex.shutdown()
        self.node.destroy_node()


@pytest.mark.ros
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_a_faulted_sim_goes_on_publishing_over_dds_and_its_reset_leads_back(ros_context, mode):
    from std_srvs.srv import SetBool, Trigger

    extra = {"stall_republish": 0.0, "startup_republish": 0.05} if mode == "lockstep" else {}
    sim = _make_sim(ros_context, mode=mode, diagnostics_rate_hz=20.0, **extra)
    peer = Peer(ros_context, sim)
    try:
        assert spin_until(peer.ex, lambda: peer.node.count_subscribers(topics.TENSION_COMMAND.name) > 0)
        assert peer.loop_until(lambda: len(peer.joints) >= 20, CMD), "no loop"
        assert peer.loop_until(lambda: peer.state and peer.state[-1] == "enabled", CMD)
        sim.core.plant.data.qvel[:] = np.nan  # the real plant's state broken: the next step diverges
        assert peer.loop_until(lambda: peer.state[-1] == "fault", CMD), peer.state
        n = len(peer.joints)
        # states go on coming, time goes on, the last finite state held, the pretension applied
        assert peer.loop_until(lambda: len(peer.joints) >= n + 20, CMD), "silent in fault"
        recent = peer.joints[n:]
        stamps = peer.stamps(recent)
        assert all(b > a for a, b in zip(stamps, stamps[1:], strict=False))
        assert all(list(m.position) == list(recent[0].position) for m in recent)
        assert np.isfinite(recent[0].position).all()
        assert peer.loop_until(lambda: np.allclose(peer.applied[-1].effort, LO), CMD)

        def reported():
            got = peer.statuses("ltdm_sim: plant")
            return bool(got) and got[-1]["level"] == "ERROR"

        assert peer.loop_until(reported, CMD), "the fault is not on /diagnostics"
        st = peer.statuses("ltdm_sim: plant")[-1]
        assert st["message"] == f"fault: {st['values']['fault_reason']}" and "diverged" in st["message"]
        res = peer.call(peer.enable, SetBool.Request(data=True))
        assert not res.success and res.message == f"cannot enable in state fault ({sim.core.fault_reason})"
        res = peer.call(peer.reset, Trigger.Request())
        assert res.success and res.message == "fault reset"
        assert peer.loop_until(lambda: peer.state[-1] == "connected", CMD), peer.state
        assert peer.call(peer.enable, SetBool.Request(data=True)).success
        assert peer.loop_until(lambda: peer.state[-1] == "enabled", CMD), peer.state
        n = len(peer.applied)
        assert peer.loop_until(
            lambda: len(peer.applied) > n + 5 and np.allclose(peer.applied[-1].effort, CMD), CMD
        ), "the commands are not applied again after the reset"
        assert sim.core.state == "enabled" and np.isfinite(sim.core.measurement.q).all()
        stamps = peer.stamps()
        assert all(b > a for a, b in zip(stamps, stamps[1:], strict=False)), "a stamp went back"
        if mode == "lockstep":
            # one state per command through the fault and its reset (no second loop beside it)
            assert sim.core.commands >= len({s for s in stamps if s > 0}) - 1
    finally:
        peer.close()
        sim.destroy_node()


@pytest.mark.ros
def test_old_parameter_names_start_the_sim_with_the_new_ones_set(ros_context):
    sim = _make_sim(ros_context, command_timeout=0.2, diagnostics_period=0.25)
    try:
        assert sim.get_parameter("command_timeout_s").value == 0.2
        assert sim.get_parameter("diagnostics_rate_hz").value == 4.0
        assert sim.get_parameter("command_timeout").value == 0.0
        assert sim.core.values["command_timeout_s"] == 0.2
    finally:
        sim.destroy_node()
    with pytest.raises(ParameterError, match="disagree"):
        _make_sim(ros_context, command_timeout=0.2, command_timeout_s=0.3)
    with pytest.raises(ParameterError, match="disagree"):  # the new name given at its default
        _make_sim(ros_context, command_timeout=0.2, command_timeout_s=0.05)


@pytest.mark.ros
def test_the_sim_and_the_driver_say_the_same_on_diagnostics_in_estop(ros_context):
    """One e-stop on the topic stops both (the driver on the hub emulator, and the sim): the
    same message, the same key names and the same enable refusal."""
    from ltdm_driver.driver_node import DriverNode
    from ltdm_sim.hub_emulator import HubConfig, HubEmulator
    from rclpy.parameter import Parameter
    from std_msgs.msg import Bool

    hub = HubEmulator(None, HubConfig(command_timeout_s=0.2)).start()
    driver = sim = peer = None
    try:
        driver = DriverNode(
            context=ros_context,
            parameter_overrides=[
                Parameter("hub_port", value=hub.address[1]),
                Parameter("feedback_timeout_s", value=0.5),
                Parameter("late_limit", value=1000),
                Parameter("diagnostics_rate_hz", value=20.0),
            ],
        )
        sim = _make_sim(ros_context, diagnostics_rate_hz=20.0, stall_republish=0.0)
        peer = Peer(ros_context, driver, sim)
        names = ("ltdm_driver: link", "ltdm_sim: plant")
        assert spin_until(peer.ex, lambda: all(peer.statuses(n) for n in names), timeout=30.0)
        assert spin_until(peer.ex, lambda: peer.node.count_subscribers(topics.ESTOP.name) >= 2, timeout=30.0)
        peer.estop_pub.publish(Bool(data=True))

        def both_estopped():
            return all(peer.statuses(n) and peer.statuses(n)[-1]["values"]["state"] == "estop" for n in names)

        assert spin_until(peer.ex, both_estopped, timeout=30.0)
        drv, sm = (peer.statuses(n)[-1] for n in names)
        assert drv["message"] == sm["message"] == "estop: e-stop topic"
        assert drv["level"] == sm["level"] == "ERROR"
        keys = ("state", "fault_reason", "commands_submitted", "commands_rejected", "command_timeouts")
        for key in keys:
            assert key in drv["values"] and key in sm["values"], key
            if key in ("state", "fault_reason"):
                assert drv["values"][key] == sm["values"][key], key
        assert driver.core.enable(True) == sim.core.enable(True)
        assert sim.core.enable(True) == (False, "cannot enable in state estop (e-stop topic)")
    finally:
        if peer is not None:
            peer.close()
        for n in (sim, driver):
            if n is not None:
                n.destroy_node()
        hub.stop()
