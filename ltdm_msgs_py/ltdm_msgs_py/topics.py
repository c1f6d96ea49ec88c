"""Topic and service names, message types and QoS profiles, as plain data.

The driver node and the sim node publish and subscribe exactly these, so a
controller cannot tell them apart. QoS is described by :class:`QosSpec`
(plain data, no rclpy); ``ltdm_msgs_py.ros.qos_profile`` turns one into an
``rclpy.qos.QoSProfile`` where ROS is present, and the MCAP recorder writes the
same profile into the channel metadata that rosbag2 expects.

Choice of QoS, and why:

* States coming up from the arm (joint and muscle states, end-effector) are
  sensor data published at the control rate: best effort, keep last 1
  (``SENSOR``). A late state is worthless, and a reliable queue would only add
  latency; a lost one is replaced 1 ms later.
* The tension command is reliable, keep last 1 (``COMMAND``): a subscriber
  always gets the newest command, never a queue of stale ones; the driver's
  command watchdog (not QoS) decides when a command is too old to apply.
* Experiment state, iteration summaries, e-stop and diagnostics are rare and
  must not be lost: reliable, transient-local for the latched ones
  (``LATCHED``), reliable keep-last 10 for the rest (``EVENTS``).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class QosSpec:
    """A QoS profile as plain data (the fields rosbag2 records)."""

    reliability: str  # "reliable" | "best_effort"
    durability: str  # "volatile" | "transient_local"
    history: str  # "keep_last" | "keep_all"
    depth: int


SENSOR = QosSpec("best_effort", "volatile", "keep_last", 1)
COMMAND = QosSpec("reliable", "volatile", "keep_last", 1)
EVENTS = QosSpec("reliable", "volatile", "keep_last", 10)
LATCHED = QosSpec("reliable", "transient_local", "keep_last", 1)


@dataclass(frozen=True)
class Topic:
    """A topic: its name, its ROS message type and its QoS."""

    name: str
    type: str  # "pkg/msg/Name"
    qos: QosSpec


NAMESPACE = "/ltdm"

JOINT_STATES = Topic(f"{NAMESPACE}/joint_states", "sensor_msgs/msg/JointState", SENSOR)
MUSCLE_STATES = Topic(f"{NAMESPACE}/muscle_states", "sensor_msgs/msg/JointState", SENSOR)
#: The whole measured state of one control period in one message (sensor_msgs/JointState),
#: what a controller takes: JOINT_STATES', MUSCLE_STATES' and (the sim's) EE_MEASURED's values
#: under one stamp, so that nothing has to be matched by stamp and one message a period wakes
#: the controller (in a lock-step loop each message more on the way is a DDS hop more per
#: period: docs/performance.md). Names: ``arm.JOINT_NAMES``, ``arm.MUSCLE_NAMES``, then,
#: where the hand is measured (the sim; the driver has no hand sensor), ``arm.HAND_NAMES``.
#: position: q (rad), muscle length (m), hand (m, BASE_FRAME); velocity: dq (rad/s), muscle
#: velocity (m/s), NaN for the hand; effort: NaN for the joints (no torque sensors), tension
#: (N), NaN for the hand. The driver and the sim publish it first of a period's states, the
#: separate topics after it (rviz, bags and other tools read those).
MEASUREMENT = Topic(f"{NAMESPACE}/measurement", "sensor_msgs/msg/JointState", SENSOR)
TENSION_COMMAND = Topic(f"{NAMESPACE}/tension_command", "std_msgs/msg/Float64MultiArray", COMMAND)
#: What the lower level was told to pull, per period (sensor_msgs/JointState of the 15 muscles,
#: effort only, N): the driver's tensions as sent to the hub (the command after its local term,
#: the slew limit and the safety layer's holds and clip; pretension while not enabled), the
#: sim's as applied to the plant; stamped with the time they start to act (the driver thins it
#: as its states, by ``publish_every``). ``/ltdm/tension_command``
#: is what the controller asked (and, with the controller in the driver's cycle, not a topic).
TENSION_APPLIED = Topic(f"{NAMESPACE}/tension_applied", "sensor_msgs/msg/JointState", SENSOR)
ACTIVATION = Topic(f"{NAMESPACE}/activation", "std_msgs/msg/Float64MultiArray", SENSOR)
EE_MEASURED = Topic(f"{NAMESPACE}/end_effector/measured", "geometry_msgs/msg/PointStamped", SENSOR)
EE_DESIRED = Topic(f"{NAMESPACE}/end_effector/desired", "geometry_msgs/msg/PointStamped", SENSOR)
#: Per-trial summary: data = [iteration k, mean, rms, max error (mm), mean %, samples].
ITERATION = Topic(f"{NAMESPACE}/iteration", "std_msgs/msg/Float64MultiArray", EVENTS)
#: Experiment state as a string ("idle", "running k", "paused k", ...): a phase of
#: :data:`EXPERIMENT_PHASES`, then the iteration k but for "idle".
EXPERIMENT_STATE = Topic(f"{NAMESPACE}/experiment/state", "std_msgs/msg/String", LATCHED)
#: The phases EXPERIMENT_STATE names (its first word).
EXPERIMENT_PHASES = ("idle", "returning", "running", "paused", "done", "stopped")
#: The phases in which a trial drives the arm (a return to its start, or the trial itself); in
#: the others the controller holds the pretension.
MOVING_PHASES = ("returning", "running")
#: Experiment commands as strings: "start", "pause", "resume", "stop", "reset",
#: "controller <name>", "iterations <n>" (:data:`EXPERIMENT_VERBS`).
EXPERIMENT_COMMAND = Topic(f"{NAMESPACE}/experiment/command", "std_msgs/msg/String", EVENTS)
#: The first words EXPERIMENT_COMMAND takes.
EXPERIMENT_VERBS = ("start", "pause", "resume", "stop", "reset", "controller", "iterations")
#: Driver state, one of :data:`DRIVER_STATES` (the sim node publishes the same).
DRIVER_STATE = Topic(f"{NAMESPACE}/driver/state", "std_msgs/msg/String", LATCHED)
#: The texts DRIVER_STATE carries (``ltdm_driver.safety.State``'s values).
DRIVER_STATES = ("disconnected", "connected", "enabled", "fault", "estop")
#: The one driver state in which the arm follows the controller's commands; in every other
#: one the lower level holds the pretension (a trial then measures an arm it does not drive).
ACTUATED_STATE = "enabled"
#: Publishing True latches the e-stop.
ESTOP = Topic(f"{NAMESPACE}/estop", "std_msgs/msg/Bool", EVENTS)
DIAGNOSTICS = Topic("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", EVENTS)
CLOCK = Topic("/clock", "rosgraph_msgs/msg/Clock", QosSpec("best_effort", "volatile", "keep_last", 1))

#: Services (std_srvs): name -> type.
SRV_ESTOP = (f"{NAMESPACE}/estop", "std_srvs/srv/Trigger")
SRV_RESET_ESTOP = (f"{NAMESPACE}/reset_estop", "std_srvs/srv/Trigger")
SRV_ENABLE = (f"{NAMESPACE}/enable", "std_srvs/srv/SetBool")
SRV_EXPERIMENT_START = (f"{NAMESPACE}/experiment/start", "std_srvs/srv/Trigger")
SRV_EXPERIMENT_PAUSE = (f"{NAMESPACE}/experiment/pause", "std_srvs/srv/Trigger")
SRV_EXPERIMENT_RESUME = (f"{NAMESPACE}/experiment/resume", "std_srvs/srv/Trigger")
SRV_EXPERIMENT_STOP = (f"{NAMESPACE}/experiment/stop", "std_srvs/srv/Trigger")
SRV_EXPERIMENT_RESET = (f"{NAMESPACE}/experiment/reset_learning", "std_srvs/srv/Trigger")

#: Every topic recorded in an experiment log, in a stable order.
RECORDED = (
    JOINT_STATES,
    MUSCLE_STATES,
    TENSION_COMMAND,
    ACTIVATION,
    EE_MEASURED,
    EE_DESIRED,
    ITERATION,
)

#: Frame of the arm's base (REP 103), used in every header.
BASE_FRAME = "ltdm_base"
