"""ROS 2 driver node: wires topics, services and parameters to :class:`~ltdm_driver.core.DriverCore`.

Topics (ltdm_msgs_py.topics, the same as the sim node's):

* publishes MEASUREMENT (the sample's joints and muscles in one message, what the
  controller takes; no hand entries), then JOINT_STATES (7 joints: rad, rad/s), MUSCLE_STATES (15 muscles:
  position = length m, velocity m/s, effort = tension N), stamped with the sample's time
  (the hub's clock mapped onto the host's wall clock, :class:`~ltdm_driver.clock.HubClock`;
  not the arrival, which jitters with the host's scheduling), TENSION_APPLIED (the tensions
  each command sent to the hub carried, N in ``effort``, stamped when sent: what the motors
  were told, after the local term, the slew limit and the safety holds; every
  ``publish_every``-th command, as the states), DIAGNOSTICS (link
  statistics, state, per-channel faults, success rate) and DRIVER_STATE
  (latched, on every transition);
* EE_MEASURED is *not* published: the hub has no end-effector sensor (the
  paper's visual sensor is a separate device); forward kinematics belongs to
  ltdm_control, and the driver holds no algorithm;
* subscribes TENSION_COMMAND (Float64MultiArray, 15 N) and ESTOP (Bool: True latches).

Services: SRV_ESTOP (Trigger), SRV_RESET_ESTOP (Trigger: clears an e-stop or
a fault once its cause is gone), SRV_ENABLE (SetBool).

Why a plain node and not a lifecycle node: the driver's own states
(DISCONNECTED / CONNECTED / ENABLED / FAULT / ESTOP) already are the
lifecycle a hardware link needs, with the safe behaviour defined in each; the
socket opens at start-up and only ``enable`` lets tensions through. A second
state machine on top would add transitions that must not disagree with
these. Stopping the node sends a last pretension command without FLAG_ENABLE.

Parameters: :data:`ltdm_driver.params.DRIVER_PARAMS` (validated, with
descriptions and ranges; invalid values are rejected with the reason).
Messages are built with ltdm_msgs_py.convert.
"""

from __future__ import annotations

import time

from ltdm_msgs_py.errors import LtdmError
from ltdm_msgs_py.msgtypes import ros_types
from ltdm_msgs_py.ros import PublisherWatch, declare_params, qos_profile
from rclpy.clock import Clock, ClockType
from rclpy.node import Node

from ltdm_msgs_py import arm, convert, topics, wire

from .core import ArmState, DriverCore
from .params import DRIVER_PARAMS, check_publish_every, config_from_params
from .safety import State, Transition


class DriverNode(Node):
    """The driver node (see module docs)."""

    def __init__(self, **kwargs) -> None:
        super().__init__("ltdm_driver", **kwargs)
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Bool, Float64MultiArray, String
        from std_srvs.srv import SetBool, Trigger

        self._types = ros_types()
        values = declare_params(self, DRIVER_PARAMS, self._on_params)
        self._publish_every = values["publish_every"]
        self._n_states = 0
        self.core = DriverCore(
            config_from_params(values),
            on_state=self._on_state,
            on_transition=self._on_transition,
            on_event=self._on_event,
            on_sent=self._on_sent,
        )
        self._n_sent = 0
        self._out_measurement = convert.MeasurementWriter(hand=False)
        self._out_joints = convert.CdrWriter.joint_state(arm.JOINT_NAMES, 2)
        self._out_muscles = convert.CdrWriter.joint_state(arm.MUSCLE_NAMES, 3)
        self._out_applied = convert.CdrWriter.joint_state(arm.MUSCLE_NAMES, ("effort",))
        sensor = qos_profile(topics.SENSOR)
        self._pub_measurement = self.create_publisher(JointState, topics.MEASUREMENT.name, sensor)
        self._pub_joints = self.create_publisher(JointState, topics.JOINT_STATES.name, sensor)
        self._pub_muscles = self.create_publisher(JointState, topics.MUSCLE_STATES.name, sensor)
        self._pub_applied = self.create_publisher(JointState, topics.TENSION_APPLIED.name, sensor)
        self._pub_diag = self.create_publisher(
            DiagnosticArray, topics.DIAGNOSTICS.name, qos_profile(topics.DIAGNOSTICS.qos)
        )
        self._pub_state = self.create_publisher(String, topics.DRIVER_STATE.name, qos_profile(topics.LATCHED))
        self.create_subscription(
            Float64MultiArray, topics.TENSION_COMMAND.name, self._on_command, qos_profile(topics.COMMAND)
        )
        self.create_subscription(Bool, topics.ESTOP.name, self._on_estop_topic, qos_profile(topics.ESTOP.qos))
        self.create_service(Trigger, topics.SRV_ESTOP[0], self._srv_estop)
        self.create_service(Trigger, topics.SRV_RESET_ESTOP[0], self._srv_reset)
        self.create_service(SetBool, topics.SRV_ENABLE[0], self._srv_enable)
        # On the steady clock, as the sim's timers: with use_sim_time=true (one parameter file
        # for a whole launch) and no /clock, the node's clock stands still at 0.
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._silent_since: float | None = None  # since when no hub answers (monotonic s)
        self._silence_said = -float("inf")
        self._commanders = PublisherWatch(self, topics.TENSION_COMMAND.name, "tension commands")
        self.create_timer(1.0 / values["diagnostics_rate_hz"], self._publish_diagnostics, clock=steady)
        self._publish_state_text(self.core.state.value)
        self.core.start()
        host, port = self.core.link.local_address
        self.get_logger().info(
            f"driver on {host}:{port} -> hub {values['hub_host']}:{values['hub_port']} "
            f"at {values['rate_hz']:g} Hz"
        )

    # ----- parameters ---------------------------------------------------------------------------------

    def _on_params(self, values) -> None:
        if "publish_every" in values:
            c = self.core.config
            check_publish_every(values["publish_every"], c.rate_hz, c.safety.command_timeout_s)
            self._publish_every = values["publish_every"]

    # ----- callbacks (driver thread) ----------------------------------------------------------------

    def _on_state(self, s: ArmState) -> None:
        self._n_states += 1
        if self._n_states % self._publish_every:
            return
        stamp = int(s.wall * 1e9)  # the sample's time (the hub's clock on the host's), not its arrival
        # CDR bytes from preallocated buffers: the driver's cycle pays for these publishes; the
        # measurement first (the controller's), the separate topics after it
        self._pub_measurement.publish(
            self._out_measurement.fill(stamp, s.q, s.qd, s.muscle_length, s.muscle_velocity, s.tension)
        )
        self._pub_joints.publish(self._out_joints.fill(stamp, s.q, s.qd))
        self._pub_muscles.publish(
            self._out_muscles.fill(stamp, s.muscle_length, s.muscle_velocity, s.tension)
        )

    def _on_sent(self, wall: float, tensions, flags: int) -> None:
        self._n_sent += 1
        if self._n_sent % self._publish_every:
            return
        self._pub_applied.publish(self._out_applied.fill(int(wall * 1e9), tensions))

    def _on_transition(self, tr: Transition) -> None:
        log = self.get_logger()
        text = f"{tr.old.value} -> {tr.new.value}: {tr.reason}"
        if tr.new in (State.FAULT, State.ESTOP):
            log.warn(text)
        else:
            log.info(text)
        self._publish_state_text(tr.new.value)

    def _on_event(self, now: float, text: str) -> None:
        self.get_logger().warn(f"safety: {text}")

    def _publish_state_text(self, text: str) -> None:
        self._pub_state.publish(convert.string_msg(text, self._types))

    # ----- callbacks (executor) ----------------------------------------------------------------------

    def _on_command(self, msg) -> None:
        try:
            tensions, local = convert.msg_to_command(msg)
        except LtdmError as exc:
            self.core.note_rejected(str(exc))
            self.get_logger().warn(f"tension command rejected: {exc}", throttle_duration_sec=1.0)
            return
        try:
            self.core.submit_command(tensions, local=local)
        except LtdmError as exc:
            self.get_logger().warn(f"tension command rejected: {exc}", throttle_duration_sec=1.0)

    def _on_estop_topic(self, msg) -> None:
        if msg.data:
            self.core.estop("e-stop topic")

    def _srv_estop(self, request, response):
        self.core.estop("e-stop service")
        response.success, response.message = True, "e-stop latched"
        return response

    def _srv_reset(self, request, response):
        response.success, response.message = self.core.reset()
        return response

    def _srv_enable(self, request, response):
        response.success, response.message = self.core.enable(bool(request.data))
        return response

    def _say_silent(self, st: State, age: float, session: bool) -> None:
        """While no hub answers (none yet: DISCONNECTED; or the hub of the open ``session``
        went quiet, which faults the driver): say so after 2 s, then every 10 s, with what to
        check (the link says nothing else: HELLO goes out every ``hello_interval_s`` in
        silence). ``age``: s without a feedback, as the watchdog counts it."""
        now = time.monotonic()
        quiet = session and age > self.core.config.safety.feedback_timeout_s
        if st is not State.DISCONNECTED and not quiet:
            self._silent_since = None
            return
        if self._silent_since is None:
            self._silent_since = now
        waited = now - self._silent_since if st is State.DISCONNECTED else age
        if waited < 2.0 or now - self._silence_said < 10.0:
            return
        self._silence_said = now
        c = self.core.config
        last = self.core.stats().get("last_event", "")
        self.get_logger().warn(
            f"no answer from the hub at {c.hub_host}:{c.hub_port} for {waited:.0f} s (HELLO every "
            f"{c.hello_interval_s:g} s): is it on and reachable, and are hub_host and hub_port right?"
            + (f" (last: {last})" if last else "")
        )

    def _publish_diagnostics(self) -> None:
        self._commanders.check()
        s = self.core.stats()
        st = self.core.state
        age = s["feedback_age_s"]
        self._say_silent(st, age, bool(s["hub_session"]))
        c = self.core.config
        # the hub's own name once it has answered; its address before (never an empty id)
        hw = s["hub_id"] or f"{c.hub_host}:{c.hub_port}"
        level = "ERROR" if st in (State.FAULT, State.ESTOP) else "WARN" if st is State.DISCONNECTED else "OK"
        latest = self.core.latest
        link_values = {
            k: (f"{v:.6g}" if isinstance(v, float) else v)
            for k, v in s.items()
            if k not in ("last_error",) and not isinstance(v, (list, dict))
        }
        link_values["last_error"] = s.get("last_error", "")
        statuses = [
            {
                "name": "ltdm_driver: link",
                "level": level,
                "message": st.value + (f": {s['fault_reason']}" if st in (State.FAULT, State.ESTOP) else ""),
                "hardware_id": hw,
                "values": link_values,
            }
        ]
        if latest is not None:
            ch = {}
            for i, name in enumerate(arm.MUSCLE_NAMES):
                bits = int(latest.channel_faults[i])
                ch[name] = ",".join(wire.flag_names(bits, wire.CHANNEL_FAULT_NAMES)) or "ok"
            message = ",".join(wire.flag_names(latest.hub_status, wire.STATUS_NAMES)) or "ok"
            if latest.channel_faults.any() or latest.hub_status & wire.STATUS_FAULT_MASK:
                channels_level = "ERROR"
            else:
                channels_level = "OK"
            if age > c.safety.feedback_timeout_s:  # the hub's last report, not its state now
                channels_level = "STALE"
                message = f"no feedback for {age:.1f} s; the hub's last report: {message}"
            statuses.append(
                {
                    "name": "ltdm_driver: channels",
                    "level": channels_level,
                    "message": message,
                    "hardware_id": hw,
                    "values": ch,
                }
            )
        stamp = time.time_ns()  # the wall clock, as the states' stamps (the node's clock may be sim time)
        self._pub_diag.publish(convert.diagnostic_array_msg(stamp, statuses, types=self._types, ns=True))

    def destroy_node(self) -> None:
        self.core.close()
        super().destroy_node()


def main(args=None) -> None:
    """Console script ``driver_node``."""
    from ltdm_msgs_py.ros import spin_node

    spin_node(DriverNode, args)


if __name__ == "__main__":
    main()
