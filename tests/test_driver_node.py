"""The driver node over real rclpy/DDS against the hub emulator (real plant, real UDP)."""

from __future__ import annotations

import select
import socket
import threading
import time

import numpy as np
import pytest
from conftest import enable_when_ready, spin_until
from ltdm_msgs_py.errors import ParameterError, WireError
from ltdm_sim.hub_emulator import HubConfig, HubEmulator

from ltdm_msgs_py import arm, convert, topics, wire

pytestmark = pytest.mark.ros


@pytest.fixture
def hub(frozen_heap):
    h = HubEmulator(None, HubConfig(command_timeout_s=0.2)).start()
    try:
        yield h
    finally:
        h.stop()


def test_driver_node_end_to_end(ros_context, hub):
    from ltdm_driver.driver_node import DriverNode
    from ltdm_driver.safety import State
    from ltdm_msgs_py.msgtypes import ros_types
    from ltdm_msgs_py.ros import qos_profile
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Bool, Float64MultiArray, String
    from std_srvs.srv import SetBool, Trigger

    driver = DriverNode(
        context=ros_context,
        parameter_overrides=[
            Parameter("hub_port", value=hub.address[1]),
            Parameter("feedback_timeout_s", value=0.5),
            Parameter("command_timeout_s", value=0.2),
            Parameter("late_limit", value=1000),
            Parameter("publish_every", value=5),
        ],
    )
    peer = Node("ltdm_driver_test_peer", context=ros_context)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(driver)
    ex.add_node(peer)
    try:
        got = {"joints": [], "muscles": [], "state": [], "applied": []}
        peer.create_subscription(
            JointState, topics.JOINT_STATES.name, got["joints"].append, qos_profile(topics.SENSOR)
        )
        peer.create_subscription(
            JointState, topics.MUSCLE_STATES.name, got["muscles"].append, qos_profile(topics.SENSOR)
        )
        peer.create_subscription(
            JointState, topics.TENSION_APPLIED.name, got["applied"].append, qos_profile(topics.SENSOR)
        )
        peer.create_subscription(
            String,
            topics.DRIVER_STATE.name,
            lambda m: got["state"].append(m.data),
            qos_profile(topics.LATCHED),
        )
        cmd_qos = qos_profile(topics.COMMAND)
        pub_cmd = peer.create_publisher(Float64MultiArray, topics.TENSION_COMMAND.name, cmd_qos)
        pub_estop = peer.create_publisher(Bool, topics.ESTOP.name, qos_profile(topics.ESTOP.qos))
        enable = peer.create_client(SetBool, topics.SRV_ENABLE[0])
        estop = peer.create_client(Trigger, topics.SRV_ESTOP[0])
        reset = peer.create_client(Trigger, topics.SRV_RESET_ESTOP[0])

        def call(client, request):
            assert spin_until(ex, client.service_is_ready, 30)
            fut = client.call_async(request)
            assert spin_until(ex, fut.done, 30)
            return fut.result()

        assert spin_until(ex, lambda: driver.core.state is State.CONNECTED, 30)
        assert spin_until(ex, lambda: "connected" in got["state"], 30)
        assert spin_until(ex, lambda: driver.core.latest is not None, 30)  # enable needs a feedback
        # not enabled: the driver tells the hub the pretension, and says so on TENSION_APPLIED
        assert spin_until(ex, lambda: len(got["applied"]) > 0, 30)
        a = got["applied"][-1]
        assert list(a.name) == list(arm.MUSCLE_NAMES) and len(a.position) == 0 and len(a.velocity) == 0
        np.testing.assert_array_equal(a.effort, arm.MIN_TENSION)
        # asked until accepted: the first feedback may have gone stale on a loaded VM meanwhile
        refused = []

        def enabled():
            res = call(enable, SetBool.Request(data=True))
            refused.append(res.message)
            return res.success

        assert spin_until(ex, enabled, 30), refused[-3:]

        target = np.array(arm.MIN_TENSION) + 4.0
        msg = convert.tension_command_msg(target, types=ros_types())

        def arrived():
            pub_cmd.publish(msg)
            r = hub.received[-1] if hub.received else None
            return (
                r is not None
                and r.command.flags & wire.FLAG_ENABLE
                and np.allclose(r.command.tensions, target)
                and r.accepted
            )

        assert spin_until(ex, arrived, 30), driver.core.stats()
        # what was sent is on TENSION_APPLIED, stamped on the wall clock when sent
        n_applied = len(got["applied"])

        def applied_target():
            pub_cmd.publish(msg)  # kept fresh: past the 0.2 s command time-out it is pretension
            return len(got["applied"]) > n_applied and np.allclose(got["applied"][-1].effort, target)

        assert spin_until(ex, applied_target, 30), got["applied"][-1].effort if got["applied"] else None
        a = got["applied"][-1]
        assert abs(a.header.stamp.sec + a.header.stamp.nanosec * 1e-9 - time.time()) < 5.0
        assert spin_until(ex, lambda: len(got["joints"]) > 3 and len(got["muscles"]) > 3, 30)
        m = got["muscles"][-1]
        assert list(m.name) == list(arm.MUSCLE_NAMES) and len(m.effort) == 15
        assert list(got["joints"][-1].name) == list(arm.JOINT_NAMES)
        # stamped with the samples' times (the hub's clock on the wall clock), not the arrivals:
        # every 5th state published, so the stamps step by multiples of 5 hub periods (1 ms).
        # Taken 1.5 s in: the driver's first feedbacks waited up to ~0.1 s in its socket while
        # the process started (those share their arrival's stamp).
        assert spin_until(ex, lambda: len(got["joints"]) > 300, 30)
        ns = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in got["joints"][-40:]])
        steps = np.diff(ns) * 1e-9
        # In order, and in the median the hub time between them (more where the in-process
        # emulator fell behind: its hub time is its plant's and loses what it skips, and the
        # stamps follow the host's clock there; less once after a second of slow arrivals).
        # tests/test_hub_clock.py pins the regularity on a hub that keeps time.
        assert np.all(steps > 0) and np.median(steps) > 0.005 - 1e-4, steps
        assert abs(ns[-1] * 1e-9 - time.time()) < 5.0

        # invalid commands (with the right layout otherwise) are rejected by the node, never sent,
        # and the reason is in the diagnostics' values
        for data, why in (([5.0] * 14, "15"), ([float("nan")] + [5.0] * 14, "finite")):
            bad = convert.tension_command_msg(target, types=ros_types())
            bad.data = data
            n = driver.core.counters["commands_rejected"]
            pub_cmd.publish(bad)
            assert spin_until(ex, lambda n=n: driver.core.counters["commands_rejected"] > n, 30)
            assert why in driver.core.stats()["last_reject_reason"]
        # ... and the hub goes on getting the last valid command, or pretension once it is
        # older than the command time-out, enabled: never the refused ones
        n = len(hub.received)
        assert spin_until(ex, lambda: len(hub.received) > n + 5, 30)
        after = [r.command for r in list(hub.received)[n:]]
        held = (np.asarray(target), np.asarray(arm.MIN_TENSION))
        assert all(c.flags & wire.FLAG_ENABLE for c in after), after[-1]
        assert all(any(np.allclose(c.tensions, h) for h in held) for c in after), after[-1]

        # e-stop by topic
        pub_estop.publish(Bool(data=True))
        assert spin_until(ex, lambda: driver.core.state is State.ESTOP, 30)
        assert spin_until(ex, lambda: hub.received[-1].command.flags & wire.FLAG_ESTOP, 30)
        assert spin_until(ex, lambda: "estop" in got["state"], 30)
        res = call(reset, Trigger.Request())
        assert res.success, res.message
        assert spin_until(ex, lambda: driver.core.state is State.CONNECTED, 30)

        # e-stop by service
        res = call(estop, Trigger.Request())
        assert res.success
        assert driver.core.state is State.ESTOP
        res = call(enable, SetBool.Request(data=True))
        assert not res.success and "estop" in res.message
        assert spin_until(ex, lambda: hub.received[-1].command.flags & wire.FLAG_ESTOP, 30)
    finally:
        _shut_down(ex, driver, peer)


def test_the_drivers_estop_topic_ignores_false_and_latches_on_true(ros_context, hub):
    """/ltdm/estop carries a Bool: only ``data=True`` is an e-stop. A ``False`` (a panel that
    publishes its button's state, released) leaves the arm enabled and tells the hub nothing
    of an e-stop; a ``True`` after it then e-stops, so the subscription did take the ``False``."""
    from ltdm_driver.safety import State
    from ltdm_msgs_py.ros import qos_profile
    from std_msgs.msg import Bool
    from std_srvs.srv import SetBool

    driver, peer, ex = _driver_and_peer(
        ros_context, hub.address[1], "ltdm_driver_estop_peer", feedback_timeout_s=0.5, late_limit=1000
    )
    try:
        heard = []
        qos = qos_profile(topics.ESTOP.qos)
        peer.create_subscription(Bool, topics.ESTOP.name, lambda m: heard.append(m.data), qos)
        pub_estop = peer.create_publisher(Bool, topics.ESTOP.name, qos)
        enable = peer.create_client(SetBool, topics.SRV_ENABLE[0])
        enable_when_ready(driver.core, wait=lambda pred, timeout: spin_until(ex, pred, timeout))
        assert spin_until(ex, lambda: peer.count_subscribers(topics.ESTOP.name) > 1, 30)
        seq0 = hub.received[-1].command.seq
        pub_estop.publish(Bool(data=False))
        assert spin_until(ex, lambda: heard == [False], 30), heard
        # a round trip through the driver's executor after the False was delivered: taken by now
        assert spin_until(ex, enable.service_is_ready, 30)
        fut = enable.call_async(SetBool.Request(data=True))
        assert spin_until(ex, fut.done, 30)
        assert fut.result().success, fut.result().message
        assert driver.core.state is State.ENABLED, driver.core.safety.events[-3:]
        assert not any(r.command.flags & wire.FLAG_ESTOP for r in hub.received if r.command.seq > seq0)
        pub_estop.publish(Bool(data=True))
        assert spin_until(ex, lambda: driver.core.state is State.ESTOP, 30)
        assert spin_until(ex, lambda: hub.received[-1].command.flags & wire.FLAG_ESTOP, 30)
    finally:
        _shut_down(ex, driver, peer)


class ScriptedHub:
    """A hub on 127.0.0.1 whose measurements are known: it answers HELLO with a HELLO_ACK (a
    1 kHz hub), then sends a FEEDBACK every ms (its own thread's cadence), sample ``k`` from row
    ``k % rows`` of a table of random, distinct, plausible values. Every field of every row
    differs from the others' and from the other fields' (a swapped or zeroed field matches no
    row). Motor angles are the table's muscle lengths on the arm table's spool
    (``length = MUSCLE_LENGTH_AT_ZERO - SPOOL_RADIUS * motor_pos``), worked out here, not
    by the wire module."""

    SESSION = 0x5C417ED

    def __init__(self, rows: int = 400, seed: int = 11) -> None:
        rng = np.random.default_rng(seed)
        lo, hi = np.asarray(arm.JOINT_LOWER), np.asarray(arm.JOINT_UPPER)
        self.q = np.asarray(arm.JOINT_MID) + rng.uniform(-0.25, 0.25, (rows, arm.N_JOINTS)) * (hi - lo)
        self.qd = rng.uniform(-1.0, 1.0, (rows, arm.N_JOINTS))
        at_zero = np.asarray(arm.MUSCLE_LENGTH_AT_ZERO)
        self.length = at_zero + rng.uniform(-0.03, 0.03, (rows, arm.N_MUSCLES))
        self.length_rate = rng.uniform(-0.5, 0.5, (rows, arm.N_MUSCLES))
        self.tension = rng.uniform(
            np.asarray(arm.MIN_TENSION), np.asarray(arm.MAX_TENSION), (rows, arm.N_MUSCLES)
        )
        self.motor_pos = (at_zero - self.length) / arm.SPOOL_RADIUS
        self.motor_vel = -self.length_rate / arm.SPOOL_RADIUS
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.n_sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> ScriptedHub:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(10.0)
        self.sock.close()

    def _run(self) -> None:
        period = 1e-3
        t0 = time.monotonic_ns()
        peer, seq, echo, n_commands = None, 0, 0xFFFFFFFF, 0
        due = time.monotonic()
        while not self._stop.is_set():
            if select.select([self.sock], [], [], max(0.0, due - time.monotonic()))[0]:
                data, addr = self.sock.recvfrom(4096)
                try:
                    pkt = wire.decode(data)
                except WireError:
                    continue
                if isinstance(pkt, wire.Hello):
                    peer = addr
                    ack = wire.HelloAck(
                        self.SESSION, seq, time.monotonic_ns() - t0, 1, pkt.session, "scripted hub"
                    )
                    seq += 1
                    self.sock.sendto(ack.encode(), addr)
                elif isinstance(pkt, wire.Command):
                    echo, n_commands = pkt.seq, n_commands + 1
                continue
            due = max(due + period, time.monotonic() - 5 * period)  # no long burst after a stall
            if peer is None:
                continue
            i = self.n_sent % len(self.q)
            fb = wire.Feedback(
                self.SESSION, seq, echo, 0, time.monotonic_ns() - t0, n_commands, 0,
                self.tension[i], self.motor_pos[i], self.motor_vel[i], self.q[i], self.qd[i],
                np.zeros(arm.N_MUSCLES, np.uint16),
            )  # fmt: skip
            seq += 1
            self.sock.sendto(fb.encode(), peer)
            self.n_sent += 1


def _row(table: np.ndarray, values) -> tuple[int, float]:
    """The row of ``table`` nearest ``values`` and the largest difference to it."""
    err = np.abs(table - np.asarray(values)).max(axis=1)
    k = int(np.argmin(err))
    return k, float(err[k])


def test_driver_node_publishes_the_hubs_measurements(ros_context, frozen_heap):
    """JOINT_STATES carry each feedback's joint angles (position, rad) and velocities (velocity,
    rad/s), MUSCLE_STATES its muscle lengths (position, m: the motor angles on the spool),
    their rates (velocity, m/s) and its tensions (effort, N), each message one sample's. The
    other tests looked at names and lengths only: q and qd swapped, tensions or muscle
    velocities zeroed, all went out unnoticed to the controller."""
    from ltdm_msgs_py.ros import qos_profile
    from sensor_msgs.msg import JointState

    hub = ScriptedHub().start()
    try:
        driver, peer, ex = _driver_and_peer(
            ros_context,
            hub.port,
            "ltdm_driver_values_peer",
            feedback_timeout_s=0.5,
            late_limit=1000,
            publish_every=1,
        )
        try:
            joints, muscles, measurement = [], [], []
            sensor = qos_profile(topics.SENSOR)
            peer.create_subscription(JointState, topics.JOINT_STATES.name, joints.append, sensor)
            peer.create_subscription(JointState, topics.MUSCLE_STATES.name, muscles.append, sensor)
            peer.create_subscription(JointState, topics.MEASUREMENT.name, measurement.append, sensor)
            assert spin_until(ex, lambda: min(len(joints), len(muscles), len(measurement)) >= 50, 30), (
                len(joints),
                len(muscles),
                len(measurement),
                hub.n_sent,
                driver.core.stats(),
            )
            for m in joints:
                k, err = _row(hub.q, m.position)
                assert err < 1e-9, (
                    f"joint positions {list(m.position)} are no sample's angles (off by {err:g})"
                )
                np.testing.assert_allclose(m.velocity, hub.qd[k], rtol=0, atol=1e-9, err_msg="joint velocity")
                assert len(m.effort) == 0
            for m in muscles:
                k, err = _row(hub.length, m.position)
                assert err < 1e-9, (
                    f"muscle positions {list(m.position)} are no sample's lengths (off by {err:g})"
                )
                np.testing.assert_allclose(
                    m.velocity, hub.length_rate[k], rtol=0, atol=1e-9, err_msg="muscle velocity"
                )
                np.testing.assert_allclose(m.effort, hub.tension[k], rtol=0, atol=1e-9, err_msg="tension")
            # MEASUREMENT: each message one sample's joints and muscles together (no hand entries:
            # the hub has no hand sensor), and the same sample as the two topics of its stamp
            by_stamp = {convert.time_to_ns(m.header.stamp): m for m in joints}
            matched = 0
            for m in measurement:
                assert list(m.name) == [*arm.JOINT_NAMES, *arm.MUSCLE_NAMES]
                _, q, dq, length, velocity, tension, hand = convert.msg_to_measurement(m)
                assert hand is None and np.isnan(np.asarray(m.effort)[:7]).all()
                k, err = _row(hub.q, q)
                assert err < 1e-9, f"measurement joints {list(q)} are no sample's angles (off by {err:g})"
                np.testing.assert_allclose(dq, hub.qd[k], rtol=0, atol=1e-9, err_msg="measurement dq")
                np.testing.assert_allclose(
                    length, hub.length[k], rtol=0, atol=1e-9, err_msg="measurement length"
                )
                np.testing.assert_allclose(
                    velocity, hub.length_rate[k], rtol=0, atol=1e-9, err_msg="velocity"
                )
                np.testing.assert_allclose(tension, hub.tension[k], rtol=0, atol=1e-9, err_msg="tension")
                j = by_stamp.get(convert.time_to_ns(m.header.stamp))
                if j is not None:
                    np.testing.assert_array_equal(q, j.position)
                    matched += 1
            assert matched > 10
            # many samples, not one repeated (rows are all different)
            assert len({_row(hub.q, m.position)[0] for m in joints}) > 10
            assert len({_row(hub.q, convert.msg_to_measurement(m)[1])[0] for m in measurement}) > 10
        finally:
            _shut_down(ex, driver, peer)
    finally:
        hub.stop()


def test_driver_node_rejects_invalid_parameters(ros_context):
    from ltdm_driver.driver_node import DriverNode
    from rclpy.parameter import Parameter

    with pytest.raises(ParameterError, match="hub_port"):
        DriverNode(context=ros_context, parameter_overrides=[Parameter("hub_port", value=70000)])


def _shut_down(ex, *nodes) -> None:
    """Stop ``ex``, then destroy ``nodes`` (the driver first: its stop sends the last pretension)."""
    ex.shutdown()
    for n in nodes:
        n.destroy_node()


def _driver_and_peer(ctx, port, peer_name, **params):
    """A DriverNode on hub port ``port`` with parameters ``params`` and a peer node, spun by one
    single-threaded executor: (driver, peer, executor)."""
    from ltdm_driver.driver_node import DriverNode
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    overrides = [Parameter("hub_port", value=port)] + [Parameter(k, value=v) for k, v in params.items()]
    driver = DriverNode(context=ctx, parameter_overrides=overrides)
    peer = Node(peer_name, context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(driver)
    ex.add_node(peer)
    return driver, peer, ex


def _driver_with_diagnostics(ctx, port, **params):
    """A DriverNode on ``port`` with ``params`` and a peer node collecting /diagnostics, spun
    by one executor: (driver, peer, executor, the DiagnosticArrays received)."""
    from diagnostic_msgs.msg import DiagnosticArray
    from ltdm_msgs_py.ros import qos_profile

    params.setdefault("diagnostics_rate_hz", 20.0)
    driver, peer, ex = _driver_and_peer(ctx, port, f"ltdm_driver_diag_peer_{port}", **params)
    got = []
    peer.create_subscription(
        DiagnosticArray, topics.DIAGNOSTICS.name, got.append, qos_profile(topics.DIAGNOSTICS.qos)
    )
    return driver, peer, ex, got


def test_driver_node_diagnostics_run_with_use_sim_time_and_no_clock(ros_context, hub):
    """One parameter file for a whole launch may set use_sim_time; the arm has no /clock, so the
    node's clock stands at 0: /diagnostics runs on the steady clock and is stamped with the
    wall clock, as the states are."""
    driver, peer, ex, got = _driver_with_diagnostics(ros_context, hub.address[1], use_sim_time=True)
    try:
        assert driver.get_clock().now().nanoseconds == 0  # sim time, and no /clock
        assert spin_until(ex, lambda: len(got) >= 2, 30)
        stamp = got[-1].header.stamp.sec + got[-1].header.stamp.nanosec * 1e-9
        assert abs(stamp - time.time()) < 5.0
        assert any(s.name == "ltdm_driver: link" for s in got[-1].status)
    finally:
        _shut_down(ex, driver, peer)


def test_driver_node_diagnostics_when_the_hub_goes_quiet(ros_context, hub, capfd):
    """The hub dies while the arm is enabled: the driver faults ("no valid feedback"), its
    channels entry says STALE with the age of the hub's last report (it went on showing that
    report as OK, "enabled"), the node warns that no hub answers (it did so only before a first
    answer), and the hardware_id names the hub's address before a hub has answered (it was
    empty) and the hub's own name after."""
    from diagnostic_msgs.msg import DiagnosticStatus
    from ltdm_driver.safety import State

    host, port = hub.address
    driver, peer, ex, got = _driver_with_diagnostics(ros_context, port, late_limit=1000)

    def entry(name):
        return next((s for s in got[-1].status if s.name == name), None) if got else None

    seen = []

    def warned():
        seen.append(capfd.readouterr().err)
        return "no answer from the hub at" in "".join(seen)

    try:
        # CONNECTED comes with the HELLO_ACK, an enable needs a fresh feedback too (it failed in
        # CI when asked between the two)
        enable_when_ready(driver.core, wait=lambda pred, t: spin_until(ex, pred, t))
        n = len(got)
        assert spin_until(ex, lambda: len(got) > n and entry("ltdm_driver: channels") is not None, 30)
        channels = entry("ltdm_driver: channels")
        assert channels.level == DiagnosticStatus.OK and channels.hardware_id == "ltdm-hub-emu"
        hub.stop()
        assert spin_until(ex, lambda: driver.core.state is State.FAULT, 30)
        assert "no valid feedback" in driver.core.safety.fault_reason

        def stale():
            ch = entry("ltdm_driver: channels")
            return ch is not None and ch.level == DiagnosticStatus.STALE

        assert spin_until(ex, stale, 30), entry("ltdm_driver: channels")
        channels = entry("ltdm_driver: channels")
        assert channels.message.startswith("no feedback for ") and "the hub's last report" in channels.message
        assert entry("ltdm_driver: link").level == DiagnosticStatus.ERROR
        assert spin_until(ex, warned, 30), "".join(seen)[-2000:]
        assert f"{host}:{port}" in "".join(seen)
    finally:
        _shut_down(ex, driver, peer)


def test_a_hub_that_answered_but_was_refused_is_not_said_to_be_silent(ros_context, capfd):
    """A hub at 500 Hz against a driver at 1000 Hz is refused (FAULT at its HELLO_ACK): it
    answered, so the node must not warn "no answer from the hub ... for inf s" (it did,
    every 10 s, when the lost-hub warning counted a session that never opened)."""
    from ltdm_driver.safety import State

    hub = HubEmulator(None, HubConfig(rate_hz=500.0, command_timeout_s=0.2)).start()
    try:
        driver, peer, ex, got = _driver_with_diagnostics(ros_context, hub.address[1])
        try:
            assert spin_until(ex, lambda: driver.core.state is State.FAULT, 30)
            assert "500 Hz" in driver.core.safety.fault_reason
            n = len(got)
            assert spin_until(ex, lambda: len(got) >= n + 60, 60)  # 3 s of diagnostics at 20 Hz
            err = capfd.readouterr().err
            assert "no answer from the hub" not in err and "inf s" not in err, err[-2000:]
            (link,) = [st for st in got[-1].status if st.name == "ltdm_driver: link"]
            values = {kv.key: kv.value for kv in link.values}
            assert values["feedback_age_s"] == "inf"  # no session: nothing was ever fed back
        finally:
            _shut_down(ex, driver, peer)
    finally:
        hub.stop()


def test_driver_node_says_when_no_hub_answers(ros_context, capfd):
    """A wrong address or a hub switched off: the link only says HELLO; the node warns, after
    2 s, with the address and what to check."""
    import socket

    mute = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # a port that never answers
    mute.bind(("127.0.0.1", 0))
    port = mute.getsockname()[1]
    driver, peer, ex, got = _driver_with_diagnostics(ros_context, port)
    seen = []

    def warned():
        seen.append(capfd.readouterr().err)
        return "no answer from the hub at 127.0.0.1:" in "".join(seen)

    try:
        assert spin_until(ex, warned, 30), "".join(seen)[-2000:]
        text = "".join(seen)
        assert f"127.0.0.1:{port}" in text and "hub_host and hub_port" in text
        assert driver.core.state.value == "disconnected"
        assert spin_until(ex, lambda: bool(got), 30)
        (link,) = [s for s in got[-1].status if s.name == "ltdm_driver: link"]
        assert link.hardware_id == f"127.0.0.1:{port}"  # no hub name yet: its address, never ""
    finally:
        _shut_down(ex, driver, peer)
        mute.close()
