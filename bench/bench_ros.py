"""The ROS lock-step loop (sim_node + controller_node) against bare rclpy loops of the same run.

    .venv/bin/python -P bench/bench_ros.py [--executor events|single|all] [--seconds 3]

Every row runs in its own rclpy context, one process, both nodes on one executor of the
chosen kind, spun as ``ltdm up`` spins (``up.Composition.spin``: on the EventsExecutor the
callbacks back to back in ``spin_until_future_complete``, on the others ``spin_once`` in a
loop; the lock-step row calls ``Composition.spin`` itself); the rate is counted over a window
after a warm-up. Rows (per executor):

* **bare ping-pong** (the baseline): two nodes, a ``Float64MultiArray`` of 15 each way,
  reliable keep-last-1; 2 publishes and 2 takes per round trip;
* **skeleton** (7 + 5 rclpy messages): the lock-step loop's traffic of the first sessions, before
  MEASUREMENT, without its computation: the
  "sim" answers each command with /clock, JointState (7), JointState (15) and PointStamped,
  the "controller" takes them (and /clock, as ``use_sim_time`` does) and answers the
  complete set with command, activation and desired hand position: 7 publishes and 5 takes
  per period, as rclpy message objects (``ltdm_msgs_py.convert``'s reusable writers), every
  topic reliable: how the nodes carried their messages before they took and sent CDR bytes;
* **same-message ping-pong** (the fair baseline of the lock-step loop): the loop's messages on
  its types and QoS (``ltdm_msgs_py.topics``: states and /clock best effort, the command
  reliable): the "sim" publishes MEASUREMENT, /clock, joints, muscles and hand, the
  "controller" takes MEASUREMENT and /clock and answers with command, activation and desired
  hand (8 publishes, 3 takes), carried the way the nodes carry them: published as CDR bytes
  (``convert.CdrWriter``, ``convert.MeasurementWriter``) and taken raw and decoded to arrays
  (``convert.RawDecoder``), /clock taken as a message (as rclpy's ``use_sim_time`` time
  source takes it). Everything the loop must do to move its numbers, nothing of its
  computation (the bare ping-pong moves 2 messages, not 11);
* **lock-step loop**: ``ltdm_bringup.up.Composition("sim", ...)`` with the ``sim.yaml``
  configuration (DDILC running a trial, MCAP recording on), periods/s = commands the sim
  received per wall second while the trial runs;
* **ROS-free compute** (for reading the ratios): the same ``SimCore.on_command`` and
  ``ControllerCore.add`` calls in a plain loop, no ROS, periods/s.

No pass/fail: the figures are ratios to the bare ping-pong of the same run and executor, and
the lock-step period also to the same-message ping-pong's. Both ping-pongs run before and after
the lock-step loop; the larger of each pair is the baseline (the machine is shared).
DDS stays on loopback: unset, ``ROS_AUTOMATIC_DISCOVERY_RANGE`` defaults to ``LOCALHOST`` and
``ROS_DOMAIN_ID`` to one picked at random from :data:`DOMAIN_IDS` (outside the 10-99 that
``scripts/test`` and ``tests/conftest.py`` draw from, and 42, ``ltdm up``'s); the line printed
first says which. The child processes inherit both. A discovery range other than ``LOCALHOST``
is refused.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from ltdm_msgs_py import arm

EXECUTORS = ("events", "single")


def _py_executors():
    try:
        from rclpy.executors import Executor
    except ImportError:  # pragma: no cover - no ROS: nothing to spin anyway
        return ()
    return (Executor,)


# Domains a benchmark picks from when ROS_DOMAIN_ID is unset: valid on Linux (0-101), not 0 (the
# default of any unconfigured ROS process), not 10-99 (the test runs' random range), not 42.
DOMAIN_IDS = (*range(1, 10), 100, 101)


def ros_env() -> str | None:
    """Keep DDS on loopback, on a domain of this run's own; must run before rclpy starts.

    Sets ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a random ``ROS_DOMAIN_ID`` of
    :data:`DOMAIN_IDS` where the environment has none (``os.environ``: child processes inherit
    them). Returns a line saying which, or None when the environment asks for a discovery
    range other than ``LOCALHOST`` (then nothing is changed, and nothing here may start).
    """
    import random

    if os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST") != "LOCALHOST":
        return None
    given_range = "ROS_AUTOMATIC_DISCOVERY_RANGE" in os.environ
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    given_id = bool(os.environ.get("ROS_DOMAIN_ID", "").strip())
    if not given_id:
        os.environ["ROS_DOMAIN_ID"] = str(random.SystemRandom().choice(DOMAIN_IDS))
    return (
        f"ROS: ROS_DOMAIN_ID={os.environ['ROS_DOMAIN_ID']} "
        f"({'from the environment' if given_id else 'picked at random from 1-9, 100, 101'}), "
        f"ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST ({'from the environment' if given_range else 'default'})"
    )


def _executor(kind: str, context):
    if kind == "events":
        from rclpy.experimental import EventsExecutor

        return EventsExecutor(context=context)
    if kind == "single":
        from rclpy.executors import SingleThreadedExecutor

        return SingleThreadedExecutor(context=context)
    if kind == "multi":
        from rclpy.executors import MultiThreadedExecutor

        return MultiThreadedExecutor(num_threads=2, context=context)
    raise SystemExit(f"unknown executor {kind!r}")


def _spin_for(ex, seconds: float) -> None:
    """Spin ``ex`` for ``seconds`` (wall) the way ``ltdm up`` does (``up.Composition.spin``).

    The EventsExecutor runs its callbacks back to back in one ``spin_until_future_complete``
    (ended by a timer thread; its own time-out only fires when it runs out of work, which a
    ping-pong never does); the other executors ``spin_once(timeout_sec=0.1)`` in a loop.
    """
    if isinstance(ex, _py_executors()):
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            ex.spin_once(timeout_sec=0.1)
        return
    from rclpy.task import Future

    done = Future()
    timer = threading.Timer(seconds, done.set_result, (True,))
    timer.start()
    try:
        ex.spin_until_future_complete(done, timeout_sec=seconds + 1.0)
    finally:
        timer.cancel()


def _spin_window(ex, count, seconds: float, warmup: float = 0.5, timeout: float = 30.0, ready=None) -> float:
    """Spin until ``ready()`` then count ``count()`` over ``seconds`` after ``warmup``: events per second."""
    deadline = time.monotonic() + timeout
    while ready is not None and not ready():
        if time.monotonic() > deadline:
            raise RuntimeError("the loop did not start")
        ex.spin_once(timeout_sec=0.1)
    _spin_for(ex, warmup)
    n0, t0 = count(), time.perf_counter()
    _spin_for(ex, seconds)
    n1, t1 = count(), time.perf_counter()
    if n1 <= n0:
        raise RuntimeError("the loop stalled")
    return (n1 - n0) / (t1 - t0)


class _Ctx:
    def __enter__(self):
        import rclpy

        self.ctx = rclpy.context.Context()
        rclpy.init(context=self.ctx)
        self.nodes = []
        return self

    def node(self, name: str):
        from rclpy.node import Node

        n = Node(name, context=self.ctx)
        self.nodes.append(n)
        return n

    def __exit__(self, *exc):
        import rclpy

        for n in self.nodes:
            n.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


def _qos():
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    return QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)


def bare_ping_pong(executor: str, seconds: float) -> float:
    """Round trips per second of two nodes bouncing a Float64MultiArray of 15 (see the module docs)."""
    from std_msgs.msg import Float64MultiArray

    with _Ctx() as c:
        a, b = c.node("bench_ping"), c.node("bench_pong")
        msg = Float64MultiArray(data=np.arange(15.0).tolist())
        n = [0]
        pub_a = a.create_publisher(Float64MultiArray, "bench/ping", _qos())
        pub_b = b.create_publisher(Float64MultiArray, "bench/pong", _qos())
        b.create_subscription(Float64MultiArray, "bench/ping", pub_b.publish, _qos())

        def on_pong(m):
            n[0] += 1
            pub_a.publish(m)

        a.create_subscription(Float64MultiArray, "bench/pong", on_pong, _qos())
        ex = _executor(executor, c.ctx)
        for nd in c.nodes:
            ex.add_node(nd)
        kicked = [0.0]

        def ready():  # (re)kick until the first round trip: a message sent before matching is lost
            if n[0] > 0:
                return True
            if pub_a.get_subscription_count() and pub_b.get_subscription_count():
                if time.monotonic() - kicked[0] > 0.2:
                    kicked[0] = time.monotonic()
                    pub_a.publish(msg)
            return False

        try:
            return _spin_window(ex, lambda: n[0], seconds, ready=ready)
        finally:
            ex.shutdown()


def _period_handlers(clock, joints, muscles, ee, cmd, act, ee_desired, measurement=None):
    """The lock-step traffic of one period without computation, for (publisher, writer) pairs.

    Returns ``(state, on_command, on_part)``: ``on_command(msg)`` is the sim's side (publish
    the measurement if given, then clock, joints, muscles and hand for the next period);
    ``on_part(name, stamp_ns)`` is the controller's, counting a period in ``state["periods"]``
    once "joints", "muscles" and "ee" of one stamp are in (with a measurement: once "state"
    is), then publishing command, activation and desired hand.
    """
    z7, z15, z3 = np.zeros(7), np.zeros(15), np.zeros(3)
    state = {"k": 0, "periods": 0, "got": {}}
    need = 1 if measurement is not None else 3

    def on_command(msg):
        state["k"] += 1
        ns = state["k"] * 1_000_000
        if measurement is not None:
            measurement[0].publish(measurement[1].fill(ns, z7, z7, z15, z15, z15, z3))
        clock[0].publish(clock[1].fill(ns))
        joints[0].publish(joints[1].fill(ns, z7, z7))
        muscles[0].publish(muscles[1].fill(ns, z15, z15, z15))
        ee[0].publish(ee[1].fill(ns, z3))

    def on_part(name, ns):
        got = state["got"].setdefault(ns, set())
        got.add(name)
        if len(got) == need:
            del state["got"][ns]
            state["periods"] += 1
            cmd[0].publish(cmd[1].fill(arm.MIN_TENSION))
            act[0].publish(act[1].fill(z15))
            ee_desired[0].publish(ee_desired[1].fill(ns, z3))

    return state, on_command, on_part


def _spin_periods(executor: str, c, state: dict, seconds: float, pubs, kick) -> float:
    """Spin ``c``'s nodes and count ``state["periods"]`` per second over ``seconds``.

    Until the first period, ``kick()`` (the first command) is sent every 0.2 s once every
    publisher in ``pubs`` has its subscriber.
    """
    ex = _executor(executor, c.ctx)
    for nd in c.nodes:
        ex.add_node(nd)
    kicked = [0.0]

    def ready():
        if state["periods"] > 0:
            return True
        if all(p.get_subscription_count() for p in pubs) and time.monotonic() - kicked[0] > 0.2:
            kicked[0] = time.monotonic()
            kick()
        return False

    try:
        return _spin_window(ex, lambda: state["periods"], seconds, ready=ready)
    finally:
        ex.shutdown()


def skeleton(executor: str, seconds: float) -> float:
    """Periods per second of the lock-step traffic without computation (see the module docs)."""
    from geometry_msgs.msg import PointStamped
    from ltdm_msgs_py.msgtypes import ros_types
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    from ltdm_msgs_py import convert

    T = ros_types()
    with _Ctx() as c:
        sim, ctl = c.node("bench_sim"), c.node("bench_controller")
        q = _qos()
        p_clock = sim.create_publisher(Clock, "bench/clock", q)
        p_js = sim.create_publisher(JointState, "bench/joints", q)
        p_ms = sim.create_publisher(JointState, "bench/muscles", q)
        p_ee = sim.create_publisher(PointStamped, "bench/ee", q)
        p_cmd = ctl.create_publisher(Float64MultiArray, "bench/command", q)
        p_act = ctl.create_publisher(Float64MultiArray, "bench/activation", q)
        p_eed = ctl.create_publisher(PointStamped, "bench/ee_desired", q)
        w_clock, w_ee, w_eed = convert.ClockWriter(T), convert.PointStampedWriter(types=T), None
        w_js = convert.JointStateWriter(arm.JOINT_NAMES, 2, types=T)
        w_ms = convert.JointStateWriter(arm.MUSCLE_NAMES, 3, types=T)
        w_cmd, w_act = convert.tension_command_writer(T), convert.tension_command_writer(T)
        w_eed = convert.PointStampedWriter(types=T)
        state, on_command, on_part = _period_handlers(
            (p_clock, w_clock), (p_js, w_js), (p_ms, w_ms), (p_ee, w_ee), (p_cmd, w_cmd), (p_act, w_act),
            (p_eed, w_eed),
        )  # fmt: skip

        def part(name):
            return lambda msg: on_part(name, convert.time_to_ns(msg.header.stamp))

        sim.create_subscription(Float64MultiArray, "bench/command", on_command, q)
        ctl.create_subscription(Clock, "bench/clock", lambda m: None, q)
        for name, typ in (("joints", JointState), ("muscles", JointState), ("ee", PointStamped)):
            ctl.create_subscription(typ, f"bench/{name}", part(name), q)
        pubs = (p_cmd, p_js, p_ms, p_ee, p_clock)
        kick = lambda: p_cmd.publish(w_cmd.fill(arm.MIN_TENSION))  # noqa: E731
        return _spin_periods(executor, c, state, seconds, pubs, kick)


def same_messages(executor: str, seconds: float) -> float:
    """Periods per second of a ping-pong carrying the lock-step loop's messages (see the module docs)."""
    from geometry_msgs.msg import PointStamped
    from ltdm_msgs_py.msgtypes import ros_types
    from ltdm_msgs_py.ros import qos_profile
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    from ltdm_msgs_py import convert, topics

    T = ros_types()
    with _Ctx() as c:
        sim, ctl = c.node("bench_same_sim"), c.node("bench_same_controller")

        def pub(node, typ, name, topic):
            return node.create_publisher(typ, f"bench/same/{name}", qos_profile(topic.qos))

        p_meas = pub(sim, JointState, "measurement", topics.MEASUREMENT)
        p_clock = pub(sim, Clock, "clock", topics.CLOCK)
        p_js = pub(sim, JointState, "joints", topics.JOINT_STATES)
        p_ms = pub(sim, JointState, "muscles", topics.MUSCLE_STATES)
        p_ee = pub(sim, PointStamped, "ee", topics.EE_MEASURED)
        p_cmd = pub(ctl, Float64MultiArray, "command", topics.TENSION_COMMAND)
        p_act = pub(ctl, Float64MultiArray, "activation", topics.ACTIVATION)
        p_eed = pub(ctl, PointStamped, "ee_desired", topics.EE_DESIRED)
        w_clock, w_ee = convert.CdrWriter.clock(), convert.CdrWriter.point_stamped()
        w_js = convert.CdrWriter.joint_state(arm.JOINT_NAMES, 2)
        w_ms = convert.CdrWriter.joint_state(arm.MUSCLE_NAMES, 3)
        w_cmd, w_act = convert.CdrWriter.tension_command(), convert.CdrWriter.tension_command()
        w_eed = convert.CdrWriter.point_stamped()
        w_meas = convert.MeasurementWriter(hand=True)
        d_cmd = convert.RawDecoder.tension_command(T)
        d_meas = convert.RawDecoder.measurement(T)
        state, on_sim_command, on_part = _period_handlers(
            (p_clock, w_clock), (p_js, w_js), (p_ms, w_ms), (p_ee, w_ee), (p_cmd, w_cmd), (p_act, w_act),
            (p_eed, w_eed), (p_meas, w_meas),
        )  # fmt: skip

        def on_command(data):
            d_cmd.decode(data)
            on_sim_command(data)

        def sub(node, typ, name, topic, cb, raw=True):
            node.create_subscription(typ, f"bench/same/{name}", cb, qos_profile(topic.qos), raw=raw)

        sub(sim, Float64MultiArray, "command", topics.TENSION_COMMAND, on_command)
        sub(ctl, Clock, "clock", topics.CLOCK, lambda m: None, raw=False)
        sub(
            ctl,
            JointState,
            "measurement",
            topics.MEASUREMENT,
            lambda data: on_part("state", d_meas.decode(data)[0]),
        )
        pubs = (p_cmd, p_meas, p_clock)
        kick = lambda: p_cmd.publish(w_cmd.fill(arm.MIN_TENSION))  # noqa: E731
        return _spin_periods(executor, c, state, seconds, pubs, kick)


def _sim_params(log_dir: str, duration: float, sets=()):
    from ltdm_bringup import up

    return up.node_parameters(
        "sim",
        {"iterations": "1", "log_dir": log_dir},
        [
            f"ltdm_controller:trajectory.duration={duration}",
            "ltdm_controller:experiment.return_duration=0.2",
            "ltdm_controller:experiment.settle_time=0.0",
            *sets,
        ],
    )


def lockstep(executor: str, seconds: float, log_dir: str, sets=()) -> float:
    """Control periods per second of ``ltdm up sim``'s composition while a DDILC trial runs."""
    import rclpy

    from ltdm_bringup import up

    # sim time needed: warm-up + window at up to 12,000 periods/s (one process reaches ~6,500 /s)
    duration = max(20.0, 12000 * (seconds + 1.5) / 1000)
    params = _sim_params(log_dir, duration, sets)
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    comp = None
    try:
        comp = up.Composition("sim", params, context=ctx, executor=executor)
        sim = comp.hardware.core
        deadline = time.monotonic() + 60
        while comp.phase != "running":  # the arm returns to the start, then the trial starts
            if time.monotonic() > deadline:
                raise RuntimeError("the trial did not start")
            comp.spin(timeout=0.05)
        comp.spin(timeout=0.5)  # warm-up
        n0, t0 = sim.commands, time.perf_counter()
        comp.spin(timeout=seconds)  # exactly ltdm up's loop (Composition.spin)
        rate = (sim.commands - n0) / (time.perf_counter() - t0)
        if comp.phase != "running":
            raise RuntimeError(f"the trial ended during the window ({comp.phase}): lengthen it")
        return rate
    finally:
        if comp is not None:
            comp.destroy()
        rclpy.try_shutdown(context=ctx)


def ros_free(n: int, log_dir: str) -> float:
    """Periods per second of the same SimCore/ControllerCore calls without ROS (a DDILC trial, recording)."""
    from ltdm_control.controller_node import ALL_NODE_PARAMS, ControllerCore
    from ltdm_sim.sim_node import SIM_PARAMS, SimCore

    params = _sim_params(log_dir, max(20.0, 2 * n / 1000))
    sim = SimCore(SIM_PARAMS.validate(params["ltdm_sim"]))
    ctl_values = {k: v for k, v in params["ltdm_controller"].items() if k in ALL_NODE_PARAMS.by_name}
    ctl = ControllerCore(ALL_NODE_PARAMS.validate(ctl_values))
    m = sim.measurement
    cmd = arm.MIN_TENSION
    count, t0 = 0, None
    try:
        while count < n:
            ns = int(round(m.t * 1e9))  # one MEASUREMENT, as the node takes it
            out = ctl.add("state", ns, (m.q, m.qd, m.muscle_length, m.muscle_velocity, m.tension, m.ee_pos))
            if out is not None:
                cmd = out.command
            m = sim.on_command(cmd)
            if t0 is None and ctl.session.phase == "running":
                t0 = time.perf_counter()
            elif t0 is not None:
                count += 1
        return n / (time.perf_counter() - t0)
    finally:
        ctl.close()


# ------------------------------------------------------------------------------------ two processes
# The launch files start sim_node and controller_node as two processes; these rows measure that
# deployment against a ping-pong between two processes, both sides spun as the node mains spin.


def _serve_pong(executor: str) -> None:
    """``bench_ros.py --serve-pong KIND``: the pong node of :func:`two_process_ping_pong`, spun by
    ``ltdm_msgs_py.ros.spin_node`` (the node mains' spin); ends on SIGINT."""
    from ltdm_msgs_py.ros import spin_node
    from std_msgs.msg import Float64MultiArray

    def factory():
        from rclpy.node import Node

        node = Node("bench_pong_process")
        pub = node.create_publisher(Float64MultiArray, "bench/two/pong", _qos())
        node.create_subscription(Float64MultiArray, "bench/two/ping", pub.publish, _qos())
        return node

    spin_node(factory, [], executor=executor)


def _stop(procs) -> list[str]:
    """SIGINT every process, wait, kill the stragglers; their stderr tails of failures."""
    import signal
    import subprocess

    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
    errors = []
    for proc in procs:
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:  # a process that does not stop is killed
            proc.kill()
            proc.wait()
        if proc.returncode not in (0, -2):
            errors.append(f"{proc.label}: status {proc.returncode}: {_stderr_tail(proc)}")
    return errors


def _stderr_tail(proc, chars: int = 1500) -> str:
    """The last ``chars`` characters a child (of :func:`_popen`) wrote to its stderr so far."""
    f = proc.stderr_file
    f.flush()
    f.seek(0)
    return f.read()[-chars:]


def _popen(args, env=None):
    """Start ``python -P args...`` as a child of this bench (``args``: a script and its arguments,
    or ``-m module ...``), through :func:`_child`: it ends with this process, even a killed one.

    Its stderr goes to a temporary file, not a pipe (a pipe read only at the end fills up and
    blocks a chatty child): :func:`_stderr_tail` reads it. ``proc.label`` names the child.
    """
    import subprocess

    err = tempfile.TemporaryFile(mode="w+")
    proc = subprocess.Popen(
        [sys.executable, "-P", str(Path(__file__).resolve()), "--child", str(os.getpid()), *args],
        env=env, stdout=subprocess.DEVNULL, stderr=err, text=True,
    )  # fmt: skip
    proc.stderr_file = err
    proc.label = args[1] if args[0] == "-m" else " ".join(args[1:])
    return proc


def _child(argv: list[str]) -> None:
    """``bench_ros.py --child PARENT_PID (-m MODULE | SCRIPT) ARGS...``: run the module or script
    as ``python -P`` would, ended by SIGTERM when the bench process dies (Linux PR_SET_PDEATHSIG;
    a parent gone before that is seen by its pid), so that a killed bench orphans no node."""
    import ctypes
    import runpy
    import signal

    parent, args = int(argv[0]), argv[1:]
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: the children may outlive a killed bench
        pass
    if os.getppid() != parent:
        raise SystemExit("bench_ros child: the bench process is gone")
    if args[0] == "-m":
        sys.argv = [args[1], *args[2:]]
        runpy.run_module(args[1], run_name="__main__", alter_sys=True)
    else:
        sys.argv = list(args)
        runpy.run_path(args[0], run_name="__main__")


def two_process_ping_pong(executor: str, seconds: float) -> float:
    """Round trips per second between this process and a pong process (see :func:`_serve_pong`)."""
    from std_msgs.msg import Float64MultiArray

    server = _popen([str(Path(__file__).resolve()), "--serve-pong", executor])
    try:
        with _Ctx() as c:
            a = c.node("bench_ping_process")
            n = [0]
            pub = a.create_publisher(Float64MultiArray, "bench/two/ping", _qos())

            def on_pong(m):
                n[0] += 1
                pub.publish(m)

            a.create_subscription(Float64MultiArray, "bench/two/pong", on_pong, _qos())
            msg = Float64MultiArray(data=np.arange(15.0).tolist())
            ex = _executor(executor, c.ctx)
            ex.add_node(a)
            kicked = [0.0]

            def ready():
                if server.poll() is not None:
                    raise RuntimeError(f"the pong process ended: {_stderr_tail(server)}")
                if n[0] > 0:
                    return True
                matched = pub.get_subscription_count() and a.count_publishers("bench/two/pong")
                if matched and time.monotonic() - kicked[0] > 0.2:
                    kicked[0] = time.monotonic()
                    pub.publish(msg)
                return False

            try:
                return _spin_window(ex, lambda: n[0], seconds, ready=ready, timeout=120.0)
            finally:
                ex.shutdown()
    finally:
        _stop([server])


def two_process_lockstep(executor: str, seconds: float, log_dir: str, sets=(), child=None) -> float:
    """Control periods per second of sim_node and controller_node as two processes (as
    ``sim.launch.py`` starts them: the node mains, one params file), a DDILC trial running.

    Counted from the sim's own command counter, which its /diagnostics report every 0.25 s:
    (last - first count) / (wall time between their arrivals) over the window. ``sets``: more
    ``node:name=value`` overrides (``ltdm up``'s ``--set``). ``child``: ``module -> argv
    prefix`` of a script that runs the node main (``period_breakdown.py``'s tracing), instead
    of ``-m module``.
    """
    import yaml
    from diagnostic_msgs.msg import DiagnosticArray
    from ltdm_msgs_py.ros import qos_profile
    from std_msgs.msg import String

    from ltdm_msgs_py import topics

    duration = max(20.0, 5000 * (seconds + 1.5) / 1000)
    params = _sim_params(log_dir, duration, ["ltdm_sim:diagnostics_rate_hz=4.0", *sets])
    Path(log_dir).mkdir(parents=True, exist_ok=True)
    params_file = Path(log_dir) / "params.yaml"
    params_file.write_text(yaml.safe_dump({n: {"ros__parameters": v} for n, v in params.items()}))
    env = dict(os.environ, LTDM_EXECUTOR=executor)
    ros_args = ["--ros-args", "--params-file", str(params_file)]
    procs = [
        _popen([*(child(module) if child else ["-m", module]), *ros_args], env)
        for module in ("ltdm_sim.sim_node", "ltdm_control.controller_node")
    ]
    try:
        with _Ctx() as c:
            probe = c.node("bench_lockstep_probe")
            counts: list[tuple[float, int]] = []
            phase = [""]

            def on_diag(msg):
                for st in msg.status:
                    for kv in st.values:
                        if kv.key == "commands_submitted":
                            counts.append((time.perf_counter(), int(kv.value)))

            probe.create_subscription(DiagnosticArray, topics.DIAGNOSTICS.name, on_diag, 10)
            probe.create_subscription(
                String, topics.EXPERIMENT_STATE.name, lambda m: phase.__setitem__(0, m.data),
                qos_profile(topics.EXPERIMENT_STATE.qos),
            )  # fmt: skip
            ex = _executor("single", c.ctx)
            ex.add_node(probe)
            try:

                def spin_until(pred, timeout):
                    deadline = time.monotonic() + timeout
                    while not pred():
                        for proc in procs:
                            if proc.poll() is not None:
                                raise RuntimeError("; ".join(_stop(procs)) or f"{proc.label} ended")
                        if time.monotonic() > deadline:
                            raise RuntimeError(f"time-out, experiment state {phase[0]!r}")
                        ex.spin_once(timeout_sec=0.05)

                spin_until(lambda: phase[0].startswith("running"), 120.0)
                t_warm = time.monotonic() + 0.5
                spin_until(lambda: time.monotonic() > t_warm, 10.0)
                i0 = len(counts)
                t_end = time.monotonic() + seconds
                spin_until(lambda: time.monotonic() > t_end and len(counts) >= i0 + 2, 30.0 + seconds)
                if not phase[0].startswith("running"):
                    raise RuntimeError(f"the trial ended during the window ({phase[0]}): lengthen it")
                (t0, n0), (t1, n1) = counts[i0], counts[-1]
                return (n1 - n0) / (t1 - t0)
            finally:
                ex.shutdown()
    finally:
        errors = _stop(procs)
        if errors:
            print("\n".join(errors), file=sys.stderr)


def measure_processes(executor: str, seconds: float, tmp: Path, repeat: int = 1) -> dict[str, Any]:
    """The two-process rows, interleaved: ping-pong, lock-step, ping-pong, lock-step, ..., ping-pong.

    Returns ``ping_pong`` (list of repeat + 1 rates), ``lockstep`` (list of repeat rates), periods/s,
    and ``ratios``: each lock-step period over the faster of the ping-pongs just before and after it.
    """
    pings = [two_process_ping_pong(executor, seconds)]
    locks = []
    for r in range(repeat):
        locks.append(two_process_lockstep(executor, seconds, str(tmp / f"logs_two_{executor}_{r}")))
        pings.append(two_process_ping_pong(executor, seconds))
    ratios = [max(pings[r], pings[r + 1]) / locks[r] for r in range(repeat)]
    return {"ping_pong": pings, "lockstep": locks, "ratios": ratios}


def report_processes(executor: str, r: dict[str, Any]) -> list[str]:
    """Printable lines of the two-process rows (the median ratio, and every round's)."""
    tag = f"[{executor}, 2 processes]"
    pings, locks, ratios = r["ping_pong"], r["lockstep"], r["ratios"]
    lines = [
        f"{tag} bare ping-pong (2 pub + 2 take): " + ", ".join(f"{x:,.0f}" for x in pings) + " /s",
        f"{tag} lock-step loop (two nodes): " + ", ".join(f"{x:,.0f}" for x in locks) + " /s",
        f"{tag} lock-step period over the ping-pong's: " + ", ".join(f"{x:.2f}x" for x in ratios),
        f"{tag} median: lock-step {float(np.median(locks)):,.0f} /s, period {float(np.median(ratios)):.2f}x "
        "the ping-pong's (target: >= 1000 /s and <= 2x)",
    ]
    return lines


def measure(executor: str, seconds: float, tmp: Path, skeleton_row: bool = True) -> dict[str, float]:
    """All rows for one executor, periods/s: ping_pong, skeleton, same_messages, lockstep,
    same_messages_after, ping_pong_after.

    The ping-pongs run before and after the lock-step loop (a check of load drift; the larger
    of each pair is the baseline).
    """
    out = {"ping_pong": bare_ping_pong(executor, seconds)}
    out["skeleton"] = skeleton(executor, seconds) if skeleton_row else float("nan")
    out["same_messages"] = same_messages(executor, seconds)
    out["lockstep"] = lockstep(executor, seconds, str(tmp / f"logs_{executor}"))
    out["same_messages_after"] = same_messages(executor, seconds)
    out["ping_pong_after"] = bare_ping_pong(executor, seconds)
    return out


def report(executor: str, r: dict[str, float], free: float | None = None) -> list[str]:
    """Printable lines of one executor's figures."""
    base = max(r["ping_pong"], r["ping_pong_after"])
    lines = [
        f"[{executor}] bare ping-pong (2 pub + 2 take)  {r['ping_pong']:9,.0f} /s, after: "
        f"{r['ping_pong_after']:,.0f} /s (baseline: the larger, {1e6 / base:.0f} us)",
        f"[{executor}] skeleton (7 + 5 rclpy messages)  {r['skeleton']:9,.0f} /s  "
        f"period {base / r['skeleton']:5.2f}x the ping-pong's",
    ]
    same = r.get("same_messages")
    if same is not None:
        same = max(same, r.get("same_messages_after", same))
        lines.append(
            f"[{executor}] same-message ping-pong (8 + 3)  {same:9,.0f} /s  "
            f"period {base / same:5.2f}x the ping-pong's  (the loop's messages, carried as the nodes do)"
        )
    lines.append(
        f"[{executor}] lock-step loop (ltdm up sim)     {r['lockstep']:9,.0f} /s  "
        f"period {base / r['lockstep']:5.2f}x the ping-pong's  (target: >= 1000 /s and <= 2x)"
    )
    if same is not None:
        lines.append(
            f"[{executor}] lock-step period {same / r['lockstep']:5.2f}x the same-message ping-pong's "
            "(the <= 2x target read against the same messages)"
        )
    if free is not None:
        ros_us = 1e6 / r["lockstep"] - 1e6 / free
        lines.append(
            f"[{executor}] ROS share of a lock-step period: {ros_us:.0f} us = {ros_us * base / 1e6:.2f} "
            f"ping-pong round trips (period {1e6 / r['lockstep']:.0f} us - ROS-free {1e6 / free:.0f} us)"
        )
        if same is not None:
            rest = ros_us - 1e6 / same
            lines.append(
                f"[{executor}] not explained by the compute or the same-message ping-pong "
                f"({1e6 / same:.0f} us): {rest:.0f} us per period"
            )
    return lines


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["--child"]:  # a child of _popen (the node mains, the pong), not the bench
        return _child(argv[1:])
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--executor", default="all", choices=("all", *EXECUTORS, "multi"))
    p.add_argument("--seconds", type=float, default=3.0, help="counting window of each row (s)")
    p.add_argument("--no-skeleton", action="store_true", help="skip the same-message skeleton row")
    p.add_argument(
        "--processes", action="store_true", help="also the two-process rows (the launch files' deployment)"
    )
    p.add_argument("--only-processes", action="store_true", help="only the two-process rows")
    p.add_argument("--repeat", type=int, default=1, help="two-process rows: rounds (median)")
    p.add_argument("--serve-pong", choices=(*EXECUTORS, "multi"), help=argparse.SUPPRESS)
    ns = p.parse_args(argv)
    env_line = ros_env()  # before anything starts rclpy
    if env_line is None:
        raise SystemExit(
            f"ROS_AUTOMATIC_DISCOVERY_RANGE={os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE']}: "
            "this benchmark keeps DDS on loopback (unset it, or set LOCALHOST)"
        )
    if ns.serve_pong:
        return _serve_pong(ns.serve_pong)
    print(env_line, flush=True)
    kinds = EXECUTORS if ns.executor == "all" else (ns.executor,)
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        if ns.processes or ns.only_processes:
            for kind in kinds:
                for line in report_processes(kind, measure_processes(kind, ns.seconds, tmp, ns.repeat)):
                    print(line, flush=True)
        if ns.only_processes:
            return
        free = ros_free(int(2000 * ns.seconds), str(tmp / "free"))
        print(f"ROS-free compute (SimCore + ControllerCore, DDILC, recording): {free:,.0f} /s", flush=True)
        for kind in kinds:
            for line in report(kind, measure(kind, ns.seconds, tmp, not ns.no_skeleton), free):
                print(line, flush=True)


if __name__ == "__main__":
    sys.exit(main())
