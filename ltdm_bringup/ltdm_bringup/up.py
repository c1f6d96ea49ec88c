"""``ltdm up sim|arm``: the nodes of a launch file, composed in one rclpy process.

Where the ROS ``launch`` package is missing (a pip-only machine), this starts
the same nodes as ``launch/sim.launch.py`` / ``launch/arm.launch.py`` with the
same parameters: the same YAML files (``ltdm_bringup/config/<mode>.yaml``,
ROS params-file format) and the same launch arguments, given as
``name:=value``. Both paths go through :func:`node_parameters`, so they
cannot drift apart.

* ``sim``: ``ltdm_sim`` (sim node, lock-step by default: one state and one
  /clock per command) + ``ltdm_controller`` (experiment, recording).
* ``arm``: ``ltdm_driver`` (UDP link to the hub) + ``ltdm_controller``
  (hand position from the model: the hub has no end-effector sensor).

Usage::

    ltdm up sim [name:=value ...] [--set [node:]param=value ...] [--params-file FILE]
                [--until-done] [--timeout S] [--enable]

Launch arguments (:data:`LAUNCH_ARGS`): ``controller``, ``iterations``,
``payload``, ``hub_address`` (``host[:port]``), ``log_dir``,
``use_sim_time``; an empty value keeps the YAML's. ``--set`` sets any node
parameter: ``--set ltdm_controller:ddilc.beta=-0.5``, or without a node
name on every node that declares it. ``--params-file`` reads a ROS params file as
rcl does (wildcard sections ``/**`` and ``/*`` included, in file order). Every value is
checked against the node's ParamSet before any node starts, with the reason on error.

The nodes spin in one executor (manual composition): rclpy's EventsExecutor by
default (``--executor events``; ``single`` and ``multi`` for the classic ones).
Ctrl-C (SIGINT) or SIGTERM shuts down cleanly: the controller
closes its log (a trial in progress is recorded as abandoned), the driver
sends its last pretension command, then rclpy shuts down. ``--until-done``
returns when the experiment is done (exit status 0) or stopped (1); interrupted by a
signal before it is done, with 130 (SIGINT) or 143 (SIGTERM). :data:`EXIT_STATUS` lists them.
A paused experiment (a stall, a driver fault, a pause command: the controller logs why) is
waited for, as it can be resumed (``ltdm command resume``); ``--timeout`` bounds the wait.
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from ltdm_msgs_py.errors import LtdmError, ParameterError
from ltdm_msgs_py.params import ParamSet, did_you_mean, flatten
from ltdm_msgs_py.ros import EXECUTORS, RCLPY_PARAMS

from . import BringupError

MODES = ("sim", "arm")
SIM_NODE = "ltdm_sim"
DRIVER_NODE = "ltdm_driver"
CONTROLLER_NODE = "ltdm_controller"
NODES = {"sim": (SIM_NODE, CONTROLLER_NODE), "arm": (DRIVER_NODE, CONTROLLER_NODE)}
DEFAULT_HUB_PORT = 47100


@dataclass(frozen=True)
class LaunchArg:
    """A launch argument: its name, default per mode ('' = keep the YAML value) and meaning."""

    name: str
    default: Mapping[str, str]
    description: str


#: The launch arguments of sim.launch.py and arm.launch.py (and of ``ltdm up``), in order.
LAUNCH_ARGS = (
    LaunchArg("controller", {"sim": "", "arm": ""}, "ddilc, cmc, pid or pilc"),
    LaunchArg("iterations", {"sim": "", "arm": ""}, "number of trials"),
    LaunchArg(
        "payload",
        {"sim": "", "arm": ""},
        "mass at the hand (kg): the sim's payload; on the arm written to the log metadata only",
    ),
    LaunchArg(
        "hub_address",
        {"sim": "", "arm": ""},
        "EtherCAT hub as host[:port], IPv4 or a host name (arm only: refused in sim)",
    ),
    LaunchArg("log_dir", {"sim": "", "arm": ""}, "record the trials to MCAP logs in this folder"),
    LaunchArg(
        "use_sim_time",
        {"sim": "true", "arm": "false"},
        "controller on /clock (the lock-step sim's time) instead of the wall clock",
    ),
)
ARG_NAMES = tuple(a.name for a in LAUNCH_ARGS)

#: The launch files' own argument (``ltdm up`` always runs one process): how the nodes are
#: deployed. ``one``: both in one process, exactly ``ltdm up`` (:func:`launch_command`); on the
#: arm the controller then runs in the driver's cycle, with no DDS between measurement and
#: command. ``two``: ``sim_node``/``driver_node`` and ``controller_node`` as separate processes
#: over the topics; on the arm that loop does not hold the arm on a loaded machine (the DDS
#: round trip and two processes' scheduling inside a 1 kHz loop, docs/ros.md).
PROCESSES_ARG = LaunchArg(
    "processes",
    {"sim": "one", "arm": "one"},
    "one: the nodes in one process (ltdm up; the arm's controller in the driver's cycle); "
    "two: separate processes over DDS",
)


def one_process(text: str) -> bool:
    """The ``processes`` launch argument: True for ``one``, False for ``two`` (BringupError otherwise)."""
    value = str(text).strip().lower()
    if value not in ("one", "two"):
        raise BringupError(f"processes:={text}: expected one or two")
    return value == "one"


def launch_command(
    mode: str,
    args: Mapping[str, str],
    config: str | os.PathLike | None = None,
    executable: str | os.PathLike | None = None,
) -> list[str]:
    """The command the launch files run for ``processes:=one``: ``ltdm up MODE`` on ``config``
    (default: the shipped YAML) with the non-empty launch ``args`` (name -> text), and with the
    environment's ROS settings as they are (``--keep-ros-env``: the domain and discovery range
    ros2 uses, as the ``processes:=two`` nodes do).

    ``executable``: the installed ``ltdm`` script (the launch files pass the one in
    ``lib/ltdm_bringup``, whose interpreter is the one the nodes' scripts have); default: this
    Python's ``-m ltdm_bringup.up``. The arguments are checked here (BringupError), before
    anything starts.
    """
    launch_overrides(mode, args)
    if executable is None:
        cmd = [sys.executable, "-m", "ltdm_bringup.up", mode]
    else:
        cmd = [str(executable), "up", mode]
    cmd.append("--keep-ros-env")
    if config is not None:
        cmd += ["--params-file", str(config)]
    return cmd + [f"{k}:={v}" for k, v in args.items() if str(v).strip()]


def config_path(mode: str) -> Path:
    """The YAML parameter file of ``mode`` shipped with the package."""
    if mode not in MODES:
        raise BringupError(f"unknown mode {mode!r}: choose sim or arm")
    return Path(__file__).resolve().parent / "config" / f"{mode}.yaml"


def paramsets(mode: str) -> dict[str, ParamSet]:
    """Node name -> the ParamSet its node declares (ROS-free imports)."""
    from ltdm_control.controller_node import ALL_NODE_PARAMS

    if mode == "sim":
        from ltdm_sim.sim_node import SIM_PARAMS

        return {SIM_NODE: SIM_PARAMS, CONTROLLER_NODE: ALL_NODE_PARAMS}
    if mode == "arm":
        from ltdm_driver.params import DRIVER_PARAMS

        return {DRIVER_NODE: DRIVER_PARAMS, CONTROLLER_NODE: ALL_NODE_PARAMS}
    raise BringupError(f"unknown mode {mode!r}: choose sim or arm")


def _section_matches(pattern: Sequence[str], name: Sequence[str]) -> bool:
    """rcl's match of a params-file section (tokens; ``*`` one token, ``**`` any number) to a
    node's fully qualified name (tokens)."""
    if not pattern:
        return not name
    head, rest = pattern[0], pattern[1:]
    if head == "**":
        return any(_section_matches(rest, name[i:]) for i in range(len(name) + 1))
    return bool(name) and head in ("*", name[0]) and _section_matches(rest, name[1:])


def _mixes_ints_and_floats(items: list) -> bool:
    kinds = {type(v) for v in items if not isinstance(v, bool)}
    return int in kinds and float in kinds


def load_params_file(path: str | os.PathLike, nodes: Sequence[str]) -> dict[str, dict[str, Any]]:
    """A ROS params file (``<node>: {ros__parameters: {...}}``) -> node -> {dotted name: value}
    for each of ``nodes`` (in the root namespace, as ``ltdm up`` starts them).

    As rcl reads it for a node: every section whose name matches the node's (``ltdm_sim``,
    ``/ltdm_sim``, the wildcards ``/**`` and ``/*``, ``/**/ltdm_sim``), later sections over
    earlier ones (file order). A section that matches none of ``nodes`` is an error: another
    node's, or a namespaced one (``/ns/ltdm_sim``), which rcl would not give these nodes either.
    """
    from .runner import yaml_loader

    try:
        with open(path) as fh:  # no dates: rcl reads ``2024-01-01`` as a string, so do we
            tree = yaml.load(fh, Loader=yaml_loader()) or {}  # noqa: S506 - a SafeLoader
    except OSError as exc:
        raise BringupError(f"cannot read parameter file {path}: {exc}") from None
    except UnicodeDecodeError:
        raise BringupError(f"parameter file {path} is not a text (YAML) file") from None
    except yaml.YAMLError as exc:
        why = getattr(exc, "problem", None) or "syntax error"
        raise BringupError(f"{path}: not valid YAML: {why}") from None
    if not isinstance(tree, dict):
        raise BringupError(f"{path}: expected a mapping of node names")
    out: dict[str, dict[str, Any]] = {n: {} for n in nodes}
    for section, body in tree.items():
        section = str(section)
        if not isinstance(body, dict) or not isinstance(body.get("ros__parameters", {}), dict):
            raise BringupError(f"{path}: {section} needs a 'ros__parameters' mapping")
        pattern = section.strip("/").split("/")
        targets = [n for n in nodes if _section_matches(pattern, [n])]
        if not targets:
            where = (
                f"for nodes in namespace /{'/'.join(pattern[:-1])}; ltdm up starts its nodes in the "
                f"root namespace (/{', /'.join(nodes)})"
                if pattern[-1] in ("*", "**", *nodes)
                else f"for no node of these ({', '.join(nodes)})"
            )
            raise BringupError(f"parameter file {path}: section {section!r} is {where}")
        values = flatten(body.get("ros__parameters") or {})
        for name, value in values.items():
            if isinstance(value, list) and _mixes_ints_and_floats(value):
                raise BringupError(
                    f"parameter file {path}: {section}: {name}: {value} mixes integers and floats, which "
                    "rcl refuses for the node ('Sequence should be of same type'): write every number "
                    "with a decimal point (0.0)"
                )
        for n in targets:
            out[n].update(values)
    return out


def _bool(name: str, text: str) -> bool:
    if text.lower() in ("true", "1", "yes", "on"):
        return True
    if text.lower() in ("false", "0", "no", "off"):
        return False
    raise BringupError(f"{name}:={text}: expected true or false")


_HOST_LABEL = re.compile(r"[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?\Z")


def parse_hub_address(text: str) -> tuple[str, int | None]:
    """``host[:port]`` -> (host, port or None): an IPv4 address or a host name, a port in
    [1, 65535]. The hub speaks IPv4 (docs/wire_format.md; the driver's socket is AF_INET), so an
    IPv6 address (``::1``, ``[::1]:47100``) is refused rather than split at its last colon."""
    import ipaddress

    value = text.strip()
    if "[" in value or value.count(":") > 1:
        raise BringupError(
            f"hub_address:={text}: an IPv6 address? the hub speaks IPv4 only (docs/wire_format.md); "
            "expected host[:port] with an IPv4 address or a host name"
        )
    host, colon, port = value.partition(":")
    labels = host.split(".")
    if all(label.isdigit() for label in labels):
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            raise BringupError(f"hub_address:={text}: {host!r} is not an IPv4 address") from None
    elif len(host) > 253 or not all(_HOST_LABEL.match(label) for label in labels):
        raise BringupError(f"hub_address:={text}: expected host[:port], {host!r} is not a host name")
    if not colon:
        return host, None
    try:
        number = int(port)
    except ValueError:
        raise BringupError(f"hub_address:={text}: port {port!r} is not a number") from None
    if not 1 <= number <= 65535:
        raise BringupError(f"hub_address:={text}: port {number} is not in [1, 65535]")
    return host, number


def launch_overrides(mode: str, args: Mapping[str, str]) -> dict[str, dict[str, Any]]:
    """Node parameters set by the launch arguments ``args`` (name -> text; '' = not set).

    Shared by the launch files and ``ltdm up``. Raises BringupError for an
    unknown argument or a malformed value.
    """
    if mode not in MODES:
        raise BringupError(f"unknown mode {mode!r}: choose sim or arm")
    unknown = sorted(set(args) - set(ARG_NAMES))
    if unknown:
        raise BringupError(f"unknown launch argument(s) {', '.join(unknown)}; known: {', '.join(ARG_NAMES)}")
    values = {a.name: str(args.get(a.name, a.default[mode])).strip() for a in LAUNCH_ARGS}
    hw = SIM_NODE if mode == "sim" else DRIVER_NODE
    out: dict[str, dict[str, Any]] = {hw: {}, CONTROLLER_NODE: {}}
    ctl = out[CONTROLLER_NODE]
    if values["controller"]:
        ctl["experiment.controller"] = values["controller"]
    if values["iterations"]:
        ctl["experiment.iterations"] = values["iterations"]
    if values["payload"]:
        try:
            mass = float(values["payload"])
        except ValueError:
            raise BringupError(f"payload:={values['payload']}: expected a mass in kg") from None
        ctl["record.payload"] = mass
        if mode == "sim":
            out[SIM_NODE]["payload"] = mass
    if values["hub_address"]:
        if mode != "arm":
            raise BringupError(
                f"hub_address:={values['hub_address']}: the sim has no hub; hub_address is for the "
                "arm (ltdm up arm, arm.launch.py)"
            )
        host, port = parse_hub_address(values["hub_address"])
        out[DRIVER_NODE]["hub_host"] = host
        if port is not None:
            out[DRIVER_NODE]["hub_port"] = port
    if values["log_dir"]:
        ctl["record.dir"] = values["log_dir"]
        ctl["record.enabled"] = True
    if values["use_sim_time"]:
        ctl["use_sim_time"] = _bool("use_sim_time", values["use_sim_time"])
    return out


def _set_overrides(mode: str, sets: Sequence[str], sets_of: dict[str, ParamSet]) -> dict[str, dict[str, Any]]:
    from .runner import parse_scalar

    out: dict[str, dict[str, Any]] = {n: {} for n in NODES[mode]}
    for item in sets:
        key, eq, value = item.partition("=")
        if not eq or not key:
            raise BringupError(f"--set {item!r}: expected [node:]param=value")
        node, colon, name = key.partition(":")
        if not colon:
            node, name = "", key
        parsed = parse_scalar(value)  # as ``ltdm run --set`` reads it
        if node:
            if node not in out:
                raise BringupError(f"--set {item!r}: no node {node!r} in '{mode}' ({', '.join(out)})")
            targets = [node]
        else:
            targets = [n for n in out if name in sets_of[n].by_name or name in RCLPY_PARAMS]
            if not targets:
                names = [p for n in out for p in sets_of[n].by_name]
                raise BringupError(
                    f"--set {item!r}: no node of '{mode}' has a parameter {name!r}{did_you_mean(name, names)}"
                )
        for n in targets:
            out[n][name] = parsed
    return out


def check_together(node: str, values: Mapping[str, Any]) -> None:
    """The checks across parameters that ``node`` runs when it is built (each value alone is
    valid): the driver's ``config_from_params`` (``publish_every`` within the command
    time-out, ``late_after_s`` past a period ...), the sim's ``plant_config_from_params``, the
    controller's node-only rules. ``values``: all of the node's parameters. Raises the
    node's LtdmError with the reason, so ``--print-params`` does not print what the node
    would refuse.
    """
    if node == DRIVER_NODE:
        from ltdm_driver.params import config_from_params

        config_from_params(dict(values))
    elif node == SIM_NODE:
        from ltdm_sim.sim_node import plant_config_from_params

        plant_config_from_params(dict(values))
    elif node == CONTROLLER_NODE:
        from ltdm_control.build import check_trajectory_source
        from ltdm_control.controller_node import _check_node_values
        from ltdm_control.ddilc import ddilc_values

        _check_node_values(dict(values))
        check_trajectory_source(values)
        if values["experiment.controller"] == "ddilc":  # (another's ddilc.* is checked on a switch)
            ddilc_values({k[len("ddilc.") :]: v for k, v in values.items() if k.startswith("ddilc.")})


#: Node parameters only the composition sets (:class:`Composition`'s ``direct``), never a
#: parameter file or ``--set``: the controller in the driver's cycle needs the driver in the
#: same process, attached (``attach_driver``).
COMPOSITION_PARAMS = {CONTROLLER_NODE: ("direct_driver",)}


def node_parameters(
    mode: str,
    args: Mapping[str, str] | None = None,
    sets: Sequence[str] = (),
    params_file: str | os.PathLike | None = None,
) -> dict[str, dict[str, Any]]:
    """Validated parameters of every node of ``mode``: YAML, then launch arguments, then ``--set``.

    Returns node name -> {parameter: value} (values coerced to their declared
    types; ``use_sim_time`` passes as a bool). Raises BringupError with the
    reason for an unknown node or parameter or a bad value, and for the controller's
    ``direct_driver`` (:data:`COMPOSITION_PARAMS`: the composition sets it).
    """
    sets_of = paramsets(mode)
    from_file = load_params_file(params_file or config_path(mode), list(sets_of))
    layers = [from_file, launch_overrides(mode, args or {}), _set_overrides(mode, sets, sets_of)]
    out = {}
    for node, spec in sets_of.items():
        merged: dict[str, Any] = {}
        for layer in layers:
            merged.update(layer.get(node, {}))
        owned = sorted(set(merged) & set(COMPOSITION_PARAMS.get(node, ())))
        if owned:
            raise BringupError(
                f"{node}: {', '.join(owned)} is not set by a parameter file or --set: ltdm up arm "
                "puts the controller in the driver's cycle itself (--via-topics: over the topics), "
                "and with no driver in the process (sim, a controller_node of its own) the "
                "controller would wait for states that never come"
            )
        # rclpy's own parameters (use_sim_time ...) pass as the nodes take them (a params review:
        # a file with start_type_description_service, which every node accepts, was refused)
        own = {k: merged.pop(k) for k in RCLPY_PARAMS if k in merged}
        try:
            values = spec.validate(merged, partial=True)
        except ParameterError as exc:
            raise BringupError(f"{node}: {exc}") from None
        try:
            check_together(node, {**spec.defaults(), **values})
            if node == SIM_NODE:  # a deprecated alias and its new name, both given, must agree
                from ltdm_sim.sim_node import resolve_deprecated

                resolve_deprecated(values, explicit=True)
        except LtdmError as exc:
            raise BringupError(f"{node}: {exc}") from None
        for k, v in own.items():
            values[k] = v if isinstance(v, bool) else _bool(f"{node}.{k}", str(v))
        out[node] = values
    sync_control_period(mode, out)
    return out


def sync_control_period(mode: str, params: dict[str, dict[str, Any]], *, direct: bool = False) -> None:
    """Set the controller's ``control_period`` to the period of its measurements, in
    ``params`` (:func:`node_parameters`' form): the sim's ``period``; the driver's
    ``publish_every / rate_hz`` over the topics, ``1 / rate_hz`` with ``direct`` (the
    controller in the driver's cycle, every cycle; then it is set whatever was given).
    BringupError if another value was given (a parameter file, ``--set``), or if the period is
    outside the parameter's range. The controller's trajectory, muscles and learning run at
    it: at another period than the measurements', a trial runs at the wrong speed."""
    hw = SIM_NODE if mode == "sim" else DRIVER_NODE
    values = {**paramsets(mode)[hw].defaults(), **params.get(hw, {})}
    if mode == "sim":
        period, what = float(values["period"]), f"{hw}'s period"
    elif direct:
        period, what = 1.0 / float(values["rate_hz"]), f"1 / {hw}'s rate_hz (in its cycle)"
    else:
        every = int(values["publish_every"])
        period = every / float(values["rate_hz"])
        what = f"{hw}'s publish_every / rate_hz" if every > 1 else f"1 / {hw}'s rate_hz"
    ctl = params.setdefault(CONTROLLER_NODE, {})
    given = ctl.get("control_period")
    if not direct and given is not None and abs(float(given) - period) > 1e-9 * period:
        raise BringupError(
            f"{CONTROLLER_NODE}: control_period={given:g} s (from a parameter file or --set), but "
            f"the {what} is {period:g} s: they must agree (remove control_period: ltdm up "
            "derives it from the hardware node)"
        )
    try:
        ctl["control_period"] = paramsets(mode)[CONTROLLER_NODE]["control_period"].validate(period)
    except ParameterError as exc:
        why = f"{CONTROLLER_NODE}: the {what} gives control_period {period:g} s: {exc}"
        raise BringupError(why) from None


# ----------------------------------------------------------------------------- composition


class Composition:
    """The nodes of one mode in one process, on one executor (default: the EventsExecutor).

    Args:
        mode: "sim" or "arm".
        params: :func:`node_parameters` output.
        context: rclpy context (default: the global one, initialised by the caller).
        enable: arm only: enable the driver once it is connected (tensions reach the motors).
        threads: threads of the ``"multi"`` executor (default 4).
        executor: ``"events"`` (default: rclpy's EventsExecutor, experimental in Jazzy,
            several times faster per callback: the lock-step loop then keeps 1 kHz),
            ``"single"`` (SingleThreadedExecutor) or ``"multi"`` (MultiThreadedExecutor).
        controller_kwargs: extra arguments of the controller's ``make_node`` (tests: model, trajectory).
        direct: arm only: the controller commands the driver from the driver's own cycle
            (``direct_driver``: the newest state in, the command out in the same cycle, no DDS
            inside the loop; docs/ros.md). False: over the topics, as separate processes would.
    """

    def __init__(
        self,
        mode: str,
        params: Mapping[str, Mapping[str, Any]],
        *,
        context=None,
        enable=False,
        threads: int | None = None,
        executor: str = "events",
        controller_kwargs: Mapping[str, Any] | None = None,
        direct: bool = True,
    ) -> None:
        from ltdm_control.controller_node import make_node as make_controller
        from ltdm_msgs_py.ros import is_events_executor, make_executor
        from rclpy.parameter import Parameter

        self.direct = bool(direct) and mode == "arm"
        if self.direct:
            params = {**params, CONTROLLER_NODE: {**params.get(CONTROLLER_NODE, {}), "direct_driver": True}}
            sync_control_period(mode, params, direct=True)  # every cycle, whatever publish_every

        def overrides(node):
            return [Parameter(k, value=v) for k, v in params.get(node, {}).items()]

        if executor not in EXECUTORS:
            raise BringupError(f"unknown executor {executor!r} ({', '.join(EXECUTORS)})")
        if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
            raise BringupError(f"threads={threads!r}: the multi-threaded executor needs at least 1 thread")
        self.mode = mode
        self.context = context
        self.enable = bool(enable)
        self._enable_refusals = 0
        self.nodes = []
        self.executor = None
        self._added = []  # the nodes added to the executor (destroy removes these)
        self._spinner = None
        try:
            # The controller first: building it (trajectory, IK, compiled kernels) holds the
            # interpreter for a second or more, which would starve a driver whose link already
            # streams at 1 kHz, and its feedback watchdog would fault.
            self.controller = make_controller(
                context=context, parameter_overrides=overrides(CONTROLLER_NODE), **(controller_kwargs or {})
            )
            self.nodes.append(self.controller)
            if mode == "sim":
                from ltdm_sim.sim_node import make_node as make_sim

                self.hardware = make_sim(context=context, parameter_overrides=overrides(SIM_NODE))
            else:
                from ltdm_driver.driver_node import DriverNode

                self.hardware = DriverNode(context=context, parameter_overrides=overrides(DRIVER_NODE))
            self.nodes.insert(0, self.hardware)  # at once: an interrupt now still destroys it
            if mode != "sim" and self.direct:
                self.controller.attach_driver(self.hardware.core)
            # Inside the guard: an executor that cannot be built must still destroy the nodes
            # (on the arm, the driver's destroy sends its last pretension and closes the link).
            # (the EventsExecutor, or the single-threaded one on an rclpy without it)
            kind = "single" if executor == "multi" and threads == 1 else executor
            self.executor = make_executor(kind, context, threads=threads or 4)
            if is_events_executor(self.executor):
                self.controller.state_listeners.append(lambda text: self._wake())
            for n in self.nodes:
                self.executor.add_node(n)
                self._added.append(n)
        except BaseException:
            self.destroy()
            raise

    @property
    def phase(self) -> str:
        """The experiment's phase (``session.phase``)."""
        return self.controller.core.session.phase

    def _maybe_enable(self) -> None:
        """``--enable``: one enable, at the first CONNECTED with the hub's first feedback (tried
        again at every check while the driver refuses it, e.g. for feedback a moment old).

        Never after an e-stop or a fault: a reset must not lead straight back to ENABLED
        (the driver's rule), so if the driver went there first, ``--enable`` is dropped and
        the operator enables on purpose (``/ltdm/enable``) once the cause is gone.
        """
        if not (self.enable and self.mode == "arm"):
            return
        from ltdm_driver.safety import State

        core = self.hardware.core
        log = self.hardware.get_logger()
        if core.state in (State.ESTOP, State.FAULT):
            self.enable = False
            log.warn(
                f"--enable dropped: the driver went to {core.state.value} before its first enable "
                f"({core.safety.fault_reason}); enable it with /ltdm/enable once that is cleared"
            )
        elif core.state is State.CONNECTED and core.latest is not None:  # the hub's first feedback is in
            ok, msg = core.enable(True)
            if ok:
                self.enable = False
                log.info(f"enable: {msg}")
            else:  # not yet (the feedback paused a moment): tried again at the next check
                self._enable_refusals += 1
                if self._enable_refusals == 1 or self._enable_refusals % 50 == 0:
                    log.warn(f"enable: {msg} (trying again)")

    #: Longest time (s, wall) the EventsExecutor runs callbacks before :meth:`spin` checks the
    #: signal event, the time-out and the driver's enable again (a phase change: at once).
    CHECK_PERIOD = 0.02

    def spin(self, *, until_done: bool = False, timeout: float | None = None, stop=None) -> int:
        """Spin until shutdown (or the experiment ends with ``until_done``, or ``timeout`` s wall).

        ``stop``: an optional ``threading.Event`` that ends the spinning (set by the signal handler).
        Returns 0 (done, or shut down by a signal), 1 (stopped), 2 (``until_done`` and the
        controller refused its autostart: no experiment will come by itself; the reason in
        ``controller.core.autostart_refused``), 3 (time-out).

        On the EventsExecutor the callbacks run back to back inside one
        ``spin_until_future_complete`` (not one ``spin_once`` per callback: a Python round trip
        per message); a new experiment state (the controller's EXPERIMENT_STATE) ends it at once,
        a waker thread every :data:`CHECK_PERIOD` s, so the checks below still run.
        """
        from ltdm_msgs_py.ros import Spinner
        from rclpy.executors import ExternalShutdownException

        deadline = None if timeout is None else time.monotonic() + timeout
        ok = self.context.ok if self.context is not None else _global_ok
        try:
            with Spinner(self.executor, check_period=self.CHECK_PERIOD) as self._spinner:
                while ok() and not (stop is not None and stop.is_set()):
                    self._spinner.spin()
                    self._maybe_enable()
                    if until_done and self.phase in ("done", "stopped"):
                        return 0 if self.phase == "done" else 1
                    if until_done and self.phase == "idle" and self.controller.core.autostart_refused:
                        return 2
                    if deadline is not None and time.monotonic() > deadline:
                        return 3
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        finally:
            self._spinner = None
        return 0

    def _wake(self) -> None:
        """End the current chunk of :meth:`spin` (any thread)."""
        spinner = self._spinner
        if spinner is not None:
            spinner.wake()

    def destroy(self) -> None:
        """Stop the executor, then destroy the nodes (controller first: it closes its log).

        Every node is destroyed whatever the one before it raised, a KeyboardInterrupt too (a
        second Ctrl-C while the controller closed its log skipped the driver's destroy: the arm
        stayed enabled on the driver's last command; a concurrency review); the first such
        interrupt is raised again at the end. With the multi-threaded executor, callbacks still
        running are waited for (its ``shutdown`` returned at once, on this rclpy, and a callback
        could run on a node already destroyed)."""
        interrupted: BaseException | None = None
        ex = getattr(self, "executor", None)
        if ex is not None:
            try:
                for n in getattr(self, "_added", self.nodes):
                    ex.remove_node(n)
                self._added = []
                ex.shutdown(timeout_sec=5.0)
                pool = getattr(ex, "_executor", None)  # MultiThreadedExecutor's thread pool
                if pool is not None and hasattr(pool, "shutdown"):
                    pool.shutdown(wait=False, cancel_futures=True)
                    deadline = time.monotonic() + 5.0  # a hung callback must not hang the exit
                    for t in list(getattr(pool, "_threads", ())):
                        t.join(max(0.0, deadline - time.monotonic()))
            except BaseException as exc:  # noqa: BLE001 - the nodes are destroyed all the same
                interrupted = exc
            self.executor = None
        for n in reversed(self.nodes):
            try:
                n.destroy_node()
            except Exception as exc:  # noqa: BLE001 - keep shutting the others down
                print(f"ltdm up: destroying {n.get_name()}: {exc}", file=sys.stderr)
            except BaseException as exc:  # a second Ctrl-C: the others (the driver) still go down
                interrupted = interrupted or exc
        self.nodes = []
        if interrupted is not None:
            raise interrupted


def _global_ok() -> bool:
    import rclpy

    return rclpy.ok()


def _threads(text: str) -> int:
    """``--threads``: an integer >= 1 (argparse's error, exit status 2, otherwise)."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return value


def parse_args(argv: Sequence[str]) -> tuple[argparse.Namespace, dict[str, str]]:
    """Split ``argv`` into options and ``name:=value`` launch arguments."""
    p = argparse.ArgumentParser(
        prog="ltdm up",
        description="Start the sim or arm nodes with their parameters in one rclpy process.",
        epilog="launch arguments (name:=value): "
        + "; ".join(f"{a.name}: {a.description}" for a in LAUNCH_ARGS)
        + ". exit status: "
        + EXIT_STATUS,
    )
    p.add_argument("mode", choices=MODES)
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="[NODE:]PARAM=VALUE",
        help="set a node parameter (repeatable)",
    )
    p.add_argument("--params-file", help="ROS params file instead of the shipped config/<mode>.yaml")
    p.add_argument(
        "--until-done",
        action="store_true",
        help="exit when the experiment is done (0) or stopped (1); a paused one (a stall, a fault, "
        "'ltdm command pause') is waited for, to be resumed: bound the wait with --timeout; a signal "
        "before: 130 or 143",
    )
    p.add_argument("--timeout", type=float, help="give up after this many seconds (exit status 3)")
    p.add_argument("--enable", action="store_true", help="arm: enable the driver once the hub is connected")
    p.add_argument(
        "--executor",
        choices=EXECUTORS,
        default=os.environ.get("LTDM_EXECUTOR") or "events",
        help="rclpy executor: events (EventsExecutor, fastest; the single-threaded one where rclpy "
        "has none), single or multi-threaded (default: $LTDM_EXECUTOR, as the node mains take it, "
        "else events)",
    )
    p.add_argument(
        "--threads", type=_threads, default=4, help="threads of the multi-threaded executor (at least 1)"
    )
    p.add_argument(
        "--via-topics",
        action="store_true",
        help="arm: the controller answers the driver's state topics (DDS in the loop) instead of "
        "commanding it from the driver's own cycle",
    )
    p.add_argument("--print-params", action="store_true", help="print the node parameters and exit")
    p.add_argument(
        "--keep-ros-env",
        action="store_true",
        help="leave ROS_DOMAIN_ID and ROS_AUTOMATIC_DISCOVERY_RANGE as the environment has them "
        "(ROS's defaults if unset; the launch files' use); without it unset ones become 42 and LOCALHOST",
    )
    launch, rest = {}, []
    for a in argv:
        if ":=" in a and not a.startswith("-"):
            name, _, value = a.partition(":=")
            launch[name] = value
        else:
            rest.append(a)
    opts = p.parse_args(rest)
    if opts.executor not in EXECUTORS:  # argparse checks no default: $LTDM_EXECUTOR's, here
        p.error(f"LTDM_EXECUTOR={opts.executor}: expected one of {', '.join(EXECUTORS)}")
    return opts, launch


#: ``ltdm up``'s exit statuses (its help's epilog).
EXIT_STATUS = (
    "0: ended by SIGINT/SIGTERM, or with --until-done the experiment done; "
    "1: --until-done and the experiment stopped; 2: bad arguments or parameters, or an error "
    "(with --until-done also an autostart the controller refused); "
    "3: --timeout; 130/143: --until-done interrupted by SIGINT/SIGTERM before the experiment was done"
)


def interrupted_status(signum: int | None) -> int:
    """The exit status of ``--until-done`` ended by signal ``signum`` before the experiment was
    done: 128 + the signal's number, as a shell reports it (130 SIGINT, 143 SIGTERM; ``ltdm run``
    returns 130 when interrupted)."""
    return 128 + int(signum or signal.SIGINT)


def main_up(argv: Sequence[str] | None = None) -> int:
    """``ltdm up sim|arm ...``; returns the exit status (:data:`EXIT_STATUS`)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        opts, launch = parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    if opts.mode == "sim":  # the arm's options, refused as hub_address:= is
        given = [o for o, on in (("--enable", opts.enable), ("--via-topics", opts.via_topics)) if on]
        if given:
            print(
                f"ltdm: error: {' and '.join(given)}: for 'ltdm up arm' (the driver); the sim starts enabled "
                "(its start_enabled parameter), and its controller always takes its topics",
                file=sys.stderr,
            )
            return 2
    try:
        params = node_parameters(opts.mode, launch, opts.set, opts.params_file)
    except LtdmError as exc:
        print(f"ltdm: error: {exc}", file=sys.stderr)
        return 2
    if opts.print_params:
        print(yaml.safe_dump({n: {"ros__parameters": v} for n, v in params.items()}, sort_keys=False))
        return 0
    # DDS stays on this machine and on the suite's own domain unless the user says otherwise.
    if not opts.keep_ros_env:
        os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        os.environ.setdefault("ROS_DOMAIN_ID", "42")
    import rclpy
    from ltdm_msgs_py.ros import freeze_startup_heap, stop_on_signals
    from rclpy.signals import SignalHandlerOptions

    status = 0
    with stop_on_signals() as stop:
        # name:=value are launch arguments here, not ROS remaps: keep them away from rcl
        rclpy.init(args=[sys.argv[0] if sys.argv else "ltdm"], signal_handler_options=SignalHandlerOptions.NO)
        comp = None
        try:
            comp = Composition(
                opts.mode,
                params,
                enable=opts.enable,
                threads=opts.threads,
                executor=opts.executor,
                direct=not opts.via_topics,
            )
            freeze_startup_heap()  # no full-heap GC pauses while the loop runs
            status = comp.spin(until_done=opts.until_done, timeout=opts.timeout, stop=stop)
            where = f"{comp.phase}, iteration {comp.controller.core.session.k}"
            if status == 3:
                print(f"ltdm up: gave up after --timeout {opts.timeout:g} s ({where})", file=sys.stderr)
            elif status == 2:
                why = f"autostart refused: {comp.controller.core.autostart_refused}"
                print(f"ltdm: error: {why} (--until-done: nothing to wait for)", file=sys.stderr)
            elif status == 0 and stop.is_set() and opts.until_done and comp.phase != "done":
                status = interrupted_status(stop.signum)
                name = signal.Signals(stop.signum).name if stop.signum else "a signal"
                print(
                    f"ltdm up: interrupted by {name} before the experiment was done ({where})",
                    file=sys.stderr,
                )
            elif stop.is_set() and comp.phase == "idle":
                print("ltdm up: interrupted (idle: no experiment was started)", file=sys.stderr)
            elif stop.is_set() and comp.phase not in ("done", "stopped"):
                print(f"ltdm up: interrupted ({where})", file=sys.stderr)
        except KeyboardInterrupt:  # a second Ctrl-C
            done = comp is not None and comp.phase == "done"
            status = interrupted_status(signal.SIGINT) if opts.until_done and not done else 0
        except LtdmError as exc:
            print(f"ltdm: error: {exc}", file=sys.stderr)
            status = 2
        finally:
            if comp is not None:
                comp.destroy()
            rclpy.try_shutdown()
    return status


if __name__ == "__main__":
    sys.exit(main_up())
