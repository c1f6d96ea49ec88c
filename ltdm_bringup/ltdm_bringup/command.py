"""``ltdm command``: the experiment's and the arm's services from a shell without the ``ros2`` CLI.

A pip-only ROS (rclpy and the messages, no ``ros2``) still needs to start an experiment that
``ltdm up`` runs without ``autostart``, pause it, e-stop the arm and see the states::

    ltdm command start | pause | resume | stop | reset-learning   the controller's services
    ltdm command enable | disable | estop | reset-estop            the driver's (or the sim's)
    ltdm command send "iterations 20"                              a line on the command topic
    ltdm command status                                            the latched states

Each is one short-lived node in a context of its own. Exit status: 0 the service said yes (or
the line was delivered, or the states were read; ``reset-estop`` on the driver is a request:
its answer says it waits for the hub, and ``status`` shows when it is done); 1 it refused (its
reason printed); 3 nothing
answered within ``--timeout`` (no node offers the service on this ROS_DOMAIN_ID); 2 bad
arguments. ROS_AUTOMATIC_DISCOVERY_RANGE and ROS_DOMAIN_ID default as for ``ltdm up``
(LOCALHOST, 42) unless ``--keep-ros-env``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable, Sequence

from ltdm_msgs_py import topics

#: ``ltdm command NAME`` -> (service, SetBool value or None for a Trigger)
SERVICES: dict[str, tuple[str, bool | None]] = {
    "start": (topics.SRV_EXPERIMENT_START[0], None),
    "pause": (topics.SRV_EXPERIMENT_PAUSE[0], None),
    "resume": (topics.SRV_EXPERIMENT_RESUME[0], None),
    "stop": (topics.SRV_EXPERIMENT_STOP[0], None),
    "reset-learning": (topics.SRV_EXPERIMENT_RESET[0], None),
    "enable": (topics.SRV_ENABLE[0], True),
    "disable": (topics.SRV_ENABLE[0], False),
    "estop": (topics.SRV_ESTOP[0], None),
    "reset-estop": (topics.SRV_RESET_ESTOP[0], None),
}
ACTIONS = (*SERVICES, "send", "status")

#: exit statuses
OK, REFUSED, USAGE, NO_ANSWER = 0, 1, 2, 3


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ltdm command",
        description="call the experiment's and the arm's services (where the ros2 CLI is missing)",
        epilog="exit status: 0 done; 1 refused (the reason is printed); 3 no answer within --timeout; "
        "2 bad arguments",
    )
    p.add_argument("action", choices=ACTIONS)
    p.add_argument(
        "line",
        nargs="*",
        help="send: the command line, quoted or not (e.g. iterations 20, controller cmc)",
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=10.0,
        help="seconds to wait for the service or the states (default 10)",
    )
    p.add_argument(
        "--keep-ros-env",
        action="store_true",
        help="leave ROS_DOMAIN_ID and ROS_AUTOMATIC_DISCOVERY_RANGE as the environment has them "
        "(without it, unset ones become 42 and LOCALHOST, as for ltdm up)",
    )
    return p


def main(argv: Sequence[str] | None = None, out=None) -> int:
    """``ltdm command ...``; returns the exit status. ``out``: where the answer goes (stdout)."""
    out = out or sys.stdout
    try:
        opts = build_parser().parse_intermixed_args(list(sys.argv[1:] if argv is None else argv))
    except SystemExit as exc:
        return int(exc.code or 0)
    opts.line = " ".join(opts.line) if opts.line else None  # `send iterations 5`, unquoted, too
    if (opts.action == "send") != (opts.line is not None):
        what = "send needs the line to send" if opts.action == "send" else f"{opts.action} takes no argument"
        print(f"ltdm command: error: {what}", file=sys.stderr)
        return USAGE
    if not 0 < opts.timeout <= 3600:
        print(f"ltdm command: error: --timeout {opts.timeout:g}: must be within (0, 3600] s", file=sys.stderr)
        return USAGE
    if not opts.keep_ros_env:
        os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        os.environ.setdefault("ROS_DOMAIN_ID", "42")
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor

    context = Context()
    rclpy.init(args=["ltdm-command"], context=context)
    node = executor = None
    try:
        node = rclpy.create_node(f"ltdm_command_{os.getpid()}", context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        if opts.action == "status":
            return _status(node, executor, opts.timeout, out)
        if opts.action == "send":
            return _send(node, executor, opts.line, opts.timeout, out)
        return _call(node, executor, opts.action, opts.timeout, out)
    finally:
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)


def _domain() -> str:
    return f"ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID', '0')}"


def _spin_until(executor, pred: Callable[[], bool], timeout: float) -> bool:
    """Spin ``executor`` until ``pred()`` or ``timeout`` s; whether ``pred()`` came true."""
    deadline = time.monotonic() + timeout
    while not pred():
        left = deadline - time.monotonic()
        if left <= 0:
            return False
        executor.spin_once(timeout_sec=min(0.1, left))
    return True


def _call(node, executor, action: str, timeout: float, out) -> int:
    from std_srvs.srv import SetBool, Trigger

    name, value = SERVICES[action]
    kind = Trigger if value is None else SetBool
    client = node.create_client(kind, name)
    if not client.wait_for_service(timeout_sec=timeout):
        print(
            f"ltdm command: no node offers {name} on {_domain()} within {timeout:g} s: is `ltdm up` (or the "
            "launch) running, with the same ROS_DOMAIN_ID?",
            file=sys.stderr,
        )
        return NO_ANSWER
    request = kind.Request() if value is None else kind.Request(data=value)
    future = client.call_async(request)
    if not _spin_until(executor, future.done, timeout):
        print(f"ltdm command: {name} did not answer within {timeout:g} s", file=sys.stderr)
        return NO_ANSWER
    response = future.result()
    print(response.message or ("done" if response.success else "refused"), file=out)
    return OK if response.success else REFUSED


def _send(node, executor, line: str, timeout: float, out) -> int:
    from ltdm_msgs_py.ros import qos_profile
    from std_msgs.msg import String

    from .up import CONTROLLER_NODE

    topic = topics.EXPERIMENT_COMMAND
    pub = node.create_publisher(String, topic.name, qos_profile(topic.qos))

    def listeners():
        """(the controller's subscriptions this publisher can reach, how many of any node's)."""
        ok = [i for i in node.get_subscriptions_info_by_topic(topic.name) if _reachable(i.qos_profile)]
        return [i for i in ok if i.node_name == CONTROLLER_NODE], len(ok)

    def controller_listens() -> bool:
        """The controller's subscription is in the graph (not any subscriber's, a recorder's: the
        line is volatile), and this publisher has matched every one it can (the graph may show
        the controller before the match: a line published then is lost, and
        ``wait_for_all_acked`` with no reader matched says it arrived)."""
        controller, reachable = listeners()
        return bool(controller) and pub.get_subscription_count() >= reachable

    if not _spin_until(executor, controller_listens, timeout):
        subs = node.get_subscriptions_info_by_topic(topic.name)
        graph = [i for i in subs if i.node_name == CONTROLLER_NODE]
        if graph and not listeners()[0]:
            why = f"subscribes to {topic.name} with a QoS this command cannot reach ({_qos_text(graph[0])})"
        elif graph:
            why = f"subscribes to {topic.name} but did not match this command's writer within {timeout:g} s"
        else:
            why = (
                f"does not listen on {topic.name} on {_domain()} within {timeout:g} s: is the controller "
                "running, with the same ROS_DOMAIN_ID?"
            )
        print(f"ltdm command: {CONTROLLER_NODE} {why}", file=sys.stderr)
        return NO_ANSWER
    pub.publish(String(data=line))
    if not pub.wait_for_all_acked(_duration(timeout)):
        print(f"ltdm command: {line!r} not acknowledged within {timeout:g} s", file=sys.stderr)
        return NO_ANSWER
    print(
        f"sent {line!r} to {topic.name} (a refused line is said in the controller's log; "
        "`ltdm command status` shows the state)",
        file=out,
    )
    return OK


def _reachable(qos) -> bool:
    """Whether a reliable, volatile writer (this command's) can match a subscription asking
    ``qos`` (an ``rclpy.qos.QoSProfile`` as the graph reports it): not if it asks for the past
    (transient_local). Reliability cannot stand in the way of a reliable writer; deadline and
    liveliness are not compared (rclpy's ``qos_check_compatible`` flags every subscription of
    the graph for those: the graph reports them infinite, a new publisher as the default)."""
    from rclpy.qos import DurabilityPolicy

    return qos.durability != DurabilityPolicy.TRANSIENT_LOCAL


def _qos_text(info) -> str:
    """A subscription's reliability and durability, as ``ros2 topic info -v`` names them."""
    q = info.qos_profile
    return f"{q.reliability.name.lower()}, {q.durability.name.lower()}"


def _duration(seconds: float):
    from rclpy.duration import Duration

    return Duration(nanoseconds=int(seconds * 1e9))


def _status(node, executor, timeout: float, out) -> int:
    from ltdm_msgs_py.ros import qos_profile
    from std_msgs.msg import String

    got: dict[str, str] = {}
    wanted = {"experiment": topics.EXPERIMENT_STATE, "driver": topics.DRIVER_STATE}
    for key, topic in wanted.items():
        node.create_subscription(
            String, topic.name, lambda m, key=key: got.__setitem__(key, m.data), qos_profile(topic.qos)
        )
    _spin_until(executor, lambda: len(got) == len(wanted), timeout)
    if not got:
        print(
            f"ltdm command: no experiment or driver state on {_domain()} within {timeout:g} s: is `ltdm up` "
            "(or the launch) running, with the same ROS_DOMAIN_ID?",
            file=sys.stderr,
        )
        return NO_ANSWER
    for key, topic in wanted.items():
        print(f"{key}: {got.get(key, '(none published)')}  [{topic.name}]", file=out)
    return OK


if __name__ == "__main__":
    sys.exit(main())
