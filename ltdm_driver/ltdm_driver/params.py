"""The driver's parameters (one ParamSet, shared by the node and the ROS-free runner)."""

from __future__ import annotations

from typing import Any

from ltdm_msgs_py.errors import ParameterError
from ltdm_msgs_py.params import Param, ParamSet

from ltdm_msgs_py import arm

from .core import DriverConfig
from .safety import SafetyConfig

DRIVER_PARAMS = ParamSet(
    (
        Param("hub_host", "string", "127.0.0.1", "IPv4 address of the EtherCAT hub", read_only=True),
        Param("hub_port", "int", 47100, "UDP port of the hub", min=1, max=65535, read_only=True),
        Param("bind_host", "string", "",
              "local address of the driver's UDP socket; empty: 127.0.0.1 for a hub on loopback, "
              "else all interfaces (0.0.0.0)", read_only=True),
        Param("bind_port", "int", 0, "local UDP port (0: ephemeral)", min=0, max=65535, read_only=True),
        Param("rate_hz", "double", arm.CONTROL_RATE,
              "cycle rate (Hz) while the hub is silent; a cycle also runs as each of the hub's "
              "datagrams arrives (at most at twice this rate), so it follows the hub's clock",
              min=1.0, max=1000.0, read_only=True),
        Param("hello_interval_s", "double", 0.1, "HELLO period while no hub session is open (s)",
              min=0.001, max=10.0, read_only=True),
        Param("late_after_s", "double", 0.005, "a feedback gap longer than this counts as late (s)",
              min=1e-4, max=10.0, read_only=True),
        Param("command_timeout_s", "double", 0.05,
              "controller command older than this: hold pretension (s)", min=0.001, max=10.0, read_only=True),
        Param("feedback_timeout_s", "double", 0.1, "no valid feedback for this long: FAULT (s)",
              min=0.001, max=10.0, read_only=True),
        Param("joint_margin", "double", 0.1, "joint range guard margin beyond the limits (rad)",
              min=0.0, max=1.0, read_only=True),
        Param("max_consecutive_lost", "int", 20, "feedback packets lost in a row before FAULT",
              min=1, max=100000, read_only=True),
        Param("late_limit", "int", 100,
              "late feedback packets within late_window before FAULT (>= late_window: guard off)",
              min=0, max=1000000, read_only=True),
        Param("late_window", "int", 1000, "feedback packets the late limit looks at", min=1, max=1000000,
              read_only=True),
        Param("slew_limit", "double", 0.0,
              "largest rate of change of the tensions sent to the hub (N/s; from the pretension "
              "at enable); 0 disables",
              min=0.0, max=1e6, read_only=True),
        Param("min_success_rate", "double", 0.0, "command success rate below this: FAULT (0 disables)",
              min=0.0, max=1.0, read_only=True),
        Param("tension_margin", "double", 50.0,
              "a measured tension below -margin or above MAX_TENSION + margin: FAULT (N)",
              min=0.0, max=1e4, read_only=True),
        Param("max_send_errors", "int", 20, "command sends in a row refused by the OS before FAULT",
              min=1, max=100000, read_only=True),
        Param("max_joint_velocity", "double", 500.0,
              "a measured joint speed above this: FAULT (rad/s; a sensor-sanity bound by default)",
              min=0.1, max=1e4, read_only=True),
        Param("max_muscle_velocity", "double", 20.0,
              "a muscle speed from the motor encoders above this: FAULT (m/s; a sensor-sanity bound)",
              min=0.01, max=1e3, read_only=True),
        Param(
            "publish_every",
            "int",
            1,
            "publish the measurement and the joint/muscle states every n-th feedback, and the tensions "
            "applied every n-th command",
            min=1,
            max=1000,
        ),
        Param("diagnostics_rate_hz", "double", 2.0, "rate of /diagnostics (Hz)", min=1.0 / 60.0, max=100.0,
              read_only=True),
    )
)  # fmt: skip


def check_publish_every(publish_every: int, rate_hz: float, command_timeout_s: float) -> None:
    """ParameterError unless the states come often enough for the controller's answers.

    The controller answers each published state; with ``publish_every / rate_hz`` at or past
    the command time-out, the driver would fall back to the pretension between two answers.
    """
    gap = publish_every / rate_hz
    if gap >= command_timeout_s:
        raise ParameterError(
            f"publish_every={publish_every}: a state every {gap * 1e3:.0f} ms at {rate_hz:g} Hz, "
            f"not within the command time-out ({command_timeout_s * 1e3:.0f} ms): the arm would fall "
            "back to the pretension between the controller's answers"
        )


def config_from_params(values: dict[str, Any]) -> DriverConfig:
    """A DriverConfig from validated parameter values (DRIVER_PARAMS.validate(...)).

    Raises:
        ParameterError: a value out of its range, or values that do not go together.
    """
    v = DRIVER_PARAMS.validate(values)
    check_publish_every(v["publish_every"], v["rate_hz"], v["command_timeout_s"])
    return DriverConfig(
        hub_host=v["hub_host"],
        hub_port=v["hub_port"],
        bind_host=v["bind_host"],
        bind_port=v["bind_port"],
        rate_hz=v["rate_hz"],
        hello_interval_s=v["hello_interval_s"],
        late_after_s=v["late_after_s"],
        safety=SafetyConfig(
            command_timeout_s=v["command_timeout_s"],
            feedback_timeout_s=v["feedback_timeout_s"],
            joint_margin=v["joint_margin"],
            max_consecutive_lost=v["max_consecutive_lost"],
            late_limit=v["late_limit"],
            late_window=v["late_window"],
            slew_limit=v["slew_limit"],
            min_success_rate=v["min_success_rate"],
            tension_margin=v["tension_margin"],
            max_send_errors=v["max_send_errors"],
            max_joint_velocity=v["max_joint_velocity"],
            max_muscle_velocity=v["max_muscle_velocity"],
        ),
    )
