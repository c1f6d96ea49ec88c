"""Study (issue 8): would one state message per period bring the two-process lock-step loop
within 2x of the bare rclpy ping-pong?

(The nineteenth session's question. Since the twenty-first the nodes do take one state
message per period, ``topics.MEASUREMENT``: the "lock-step loop" rows below are that layout,
and the synthetic "topics" row is the one they left.)

    .venv/bin/python -P bench/shape_study.py [--rounds 3] [--seconds 3]

Not a benchmark of the nodes: synthetic two-process loops with the nodes' message types,
QoS and CDR handling (``ltdm_msgs_py.convert``), and their computation replaced by a busy
wait of the same length, so that only the message layout differs between the rows. The "sim"
runs in a child process, the "controller" in this one, both on the EventsExecutor, as the
launch files deploy the nodes. Rows, interleaved in every round:

* **ping-pong**: ``bench_ros.two_process_ping_pong``, the issue's baseline;
* **lock-step loop**: ``bench_ros.two_process_lockstep``, the real node mains (the check that
  the synthetic ``topics`` row stands for them);
* **lock-step, no log**: the same with ``record.enabled=false`` (the recorder's writer thread
  is a third busy thread on a 2-core machine);
* **topics** (today's interface): the sim answers each command with /clock, joint states,
  muscle states, hand and applied tension (5 publishes); the controller takes /clock and
  computes once joints, muscles and hand of one stamp are in (3 raw takes), then publishes
  command, activation and desired hand;
* **bundle** (one state message per period): the sim publishes first one JointState of the 7
  joints, 15 muscles and 3 hand coordinates, then the five topics above (nobody here
  subscribes to those: rviz or a bag recorder would add their cost back); the controller
  takes /clock and the bundle only, and publishes the command first;
* **bundle only**: the bundle and /clock up, the command down, nothing else: the floor of any
  layout with a state and a command per period.

The busy waits are the ROS-free compute of a period measured in the same run
(``bench_ros.ros_free``: ``SimCore`` + ``ControllerCore``, DDILC, recording), split 40 % sim,
60 % controller (the thirteenth session's profile: 63 and 93 us). Printed: each row's
periods/s and its period over the ping-pong's (the faster of the two ping-pongs around it).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_ros  # noqa: E402

from ltdm_msgs_py import arm  # noqa: E402

SHAPES = ("topics", "bundle", "bundle-only")
#: The sim's share of a period's compute.
SIM_SHARE = 0.4
#: The bundle's names: joints, muscles, the hand's x, y, z.
BUNDLE_NAMES = (*arm.JOINT_NAMES, *arm.MUSCLE_NAMES, "hand_x", "hand_y", "hand_z")


def _busy(us: float) -> None:
    """Spin the CPU for ``us`` microseconds (the computation a row stands in for)."""
    end = time.perf_counter_ns() + int(us * 1000)
    while time.perf_counter_ns() < end:
        pass


def _q(topic):
    from ltdm_msgs_py.ros import qos_profile

    return qos_profile(topic.qos)


def _types():
    from geometry_msgs.msg import PointStamped
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    return Clock, JointState, PointStamped, Float64MultiArray


def _serve_sim(shape: str, sim_us: float) -> None:
    """``--serve-sim SHAPE US``: the sim side of a row, spun as the node mains spin."""
    from ltdm_msgs_py.ros import spin_node

    from ltdm_msgs_py import convert, topics

    def factory():
        from rclpy.node import Node

        Clock, JointState, PointStamped, Float64MultiArray = _types()
        node = Node("shape_study_sim")
        pub = {
            "clock": (
                node.create_publisher(Clock, "study/clock", _q(topics.CLOCK)),
                convert.CdrWriter.clock(),
            ),
            "joints": (
                node.create_publisher(JointState, "study/joints", _q(topics.JOINT_STATES)),
                convert.CdrWriter.joint_state(arm.JOINT_NAMES, 2),
            ),
            "muscles": (
                node.create_publisher(JointState, "study/muscles", _q(topics.MUSCLE_STATES)),
                convert.CdrWriter.joint_state(arm.MUSCLE_NAMES, 3),
            ),
            "ee": (
                node.create_publisher(PointStamped, "study/ee", _q(topics.EE_MEASURED)),
                convert.CdrWriter.point_stamped(),
            ),
            "applied": (
                node.create_publisher(JointState, "study/applied", _q(topics.TENSION_APPLIED)),
                convert.CdrWriter.joint_state(arm.MUSCLE_NAMES, ("effort",)),
            ),
            "bundle": (
                node.create_publisher(JointState, "study/bundle", _q(topics.JOINT_STATES)),
                convert.CdrWriter.joint_state(BUNDLE_NAMES, 3),
            ),
        }
        z7, z15, z3, z25 = np.zeros(7), np.zeros(15), np.zeros(3), np.zeros(len(BUNDLE_NAMES))
        decode = convert.RawDecoder.tension_command().decode
        k = [0]

        def split(ns):
            for name, args in (
                ("clock", ()),
                ("joints", (z7, z7)),
                ("muscles", (z15, z15, z15)),
                ("ee", (z3,)),
                ("applied", (z15,)),
            ):
                p, w = pub[name]
                p.publish(w.fill(ns, *args))

        def on_command(data):
            decode(data)
            _busy(sim_us)
            k[0] += 1
            ns = k[0] * 1_000_000
            if shape != "topics":
                p, w = pub["bundle"]
                p.publish(w.fill(ns, z25, z25, z25))
            if shape == "bundle-only":
                p, w = pub["clock"]
                p.publish(w.fill(ns))
            else:
                split(ns)

        node.create_subscription(
            Float64MultiArray, "study/command", on_command, _q(topics.TENSION_COMMAND), raw=True
        )
        return node

    spin_node(factory, [], executor="events")


def synthetic(shape: str, seconds: float, sim_us: float, ctl_us: float) -> float:
    """Periods per second of one synthetic row (see the module docs)."""
    from ltdm_msgs_py import convert, topics

    Clock, JointState, PointStamped, Float64MultiArray = _types()
    server = bench_ros._popen([str(Path(__file__).resolve()), "--serve-sim", shape, str(sim_us)])
    try:
        with bench_ros._Ctx() as c:
            ctl = c.node("shape_study_controller")
            p_cmd = ctl.create_publisher(Float64MultiArray, "study/command", _q(topics.TENSION_COMMAND))
            p_act = ctl.create_publisher(Float64MultiArray, "study/activation", _q(topics.ACTIVATION))
            p_eed = ctl.create_publisher(PointStamped, "study/ee_desired", _q(topics.EE_DESIRED))
            w_cmd, w_act = convert.CdrWriter.tension_command(), convert.CdrWriter.tension_command()
            w_eed = convert.CdrWriter.point_stamped()
            z3, z15 = np.zeros(3), np.zeros(15)
            state = {"periods": 0, "got": {}}
            n_parts = 1 if shape != "topics" else 3

            def answer(ns):
                state["periods"] += 1
                _busy(ctl_us)
                p_cmd.publish(w_cmd.fill(arm.MIN_TENSION))
                if shape != "bundle-only":
                    p_act.publish(w_act.fill(z15))
                    p_eed.publish(w_eed.fill(ns, z3))

            def part(name, decoder):
                decode = decoder.decode

                def cb(data):
                    ns = decode(data)[0]
                    got = state["got"].setdefault(ns, set())
                    got.add(name)
                    if len(got) == n_parts:
                        del state["got"][ns]
                        answer(ns)

                return cb

            ctl.create_subscription(Clock, "study/clock", lambda m: None, _q(topics.CLOCK))
            if shape == "topics":
                T = None
                for name, typ, dec, topic in (
                    ("joints", JointState, convert.RawDecoder.joints(T), topics.JOINT_STATES),
                    ("muscles", JointState, convert.RawDecoder.muscles(T), topics.MUSCLE_STATES),
                    ("ee", PointStamped, convert.RawDecoder.point_stamped(T), topics.EE_MEASURED),
                ):
                    ctl.create_subscription(typ, f"study/{name}", part(name, dec), _q(topic), raw=True)
            else:
                dec = convert.RawDecoder._joint_state(BUNDLE_NAMES, (3,), None)
                ctl.create_subscription(
                    JointState, "study/bundle", part("bundle", dec), _q(topics.JOINT_STATES), raw=True
                )
            ex = bench_ros._executor("events", c.ctx)
            ex.add_node(ctl)
            kicked = [0.0]

            def ready():
                if server.poll() is not None:
                    raise RuntimeError(f"the sim process ended: {bench_ros._stderr_tail(server)}")
                if state["periods"] > 0:
                    return True
                if p_cmd.get_subscription_count() and ctl.count_publishers("study/clock"):
                    if time.monotonic() - kicked[0] > 0.2:
                        kicked[0] = time.monotonic()
                        p_cmd.publish(w_cmd.fill(arm.MIN_TENSION))
                return False

            try:
                return bench_ros._spin_window(
                    ex, lambda: state["periods"], seconds, ready=ready, timeout=120.0
                )
            finally:
                ex.shutdown()
    finally:
        errors = bench_ros._stop([server])
        if errors:
            print("\n".join(errors), file=sys.stderr)


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["--child"]:
        return bench_ros._child(argv[1:])
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--seconds", type=float, default=3.0, help="counting window of each row (s)")
    p.add_argument("--compute-us", type=float, help="a period's compute (us); default: measured")
    p.add_argument("--serve-sim", nargs=2, help=argparse.SUPPRESS)
    ns = p.parse_args(argv)
    env_line = bench_ros.ros_env()
    if env_line is None:
        raise SystemExit("this study keeps DDS on loopback: ROS_AUTOMATIC_DISCOVERY_RANGE must be LOCALHOST")
    if ns.serve_sim:
        return _serve_sim(ns.serve_sim[0], float(ns.serve_sim[1]))
    print(env_line, flush=True)
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        compute = ns.compute_us
        if compute is None:
            compute = 1e6 / bench_ros.ros_free(6000, str(tmp / "free"))
        sim_us, ctl_us = SIM_SHARE * compute, (1 - SIM_SHARE) * compute
        print(f"compute per period: {compute:.0f} us (sim {sim_us:.0f}, controller {ctl_us:.0f})", flush=True)
        rows = ("lock-step loop", "lock-step, no log", *SHAPES)
        ratios: dict[str, list[float]] = {r: [] for r in rows}
        for r in range(ns.rounds):
            before = bench_ros.two_process_ping_pong("events", ns.seconds)
            rates = {
                "lock-step loop": bench_ros.two_process_lockstep("events", ns.seconds, str(tmp / f"l{r}"))
            }
            rates["lock-step, no log"] = bench_ros.two_process_lockstep(
                "events", ns.seconds, str(tmp / f"n{r}"), ["ltdm_controller:record.enabled=false"]
            )
            for shape in SHAPES:
                rates[shape] = synthetic(shape, ns.seconds, sim_us, ctl_us)
            after = bench_ros.two_process_ping_pong("events", ns.seconds)
            base = max(before, after)
            line = [f"round {r + 1}: ping-pong {before:,.0f} / {after:,.0f} /s"]
            for row in rows:
                ratios[row].append(base / rates[row])
                line.append(f"{row} {rates[row]:,.0f} /s ({base / rates[row]:.2f}x)")
            print("; ".join(line), flush=True)
        for row in rows:
            xs = ratios[row]
            print(f"{row}: period over the ping-pong's, median {float(np.median(xs)):.2f}x "
                  f"(rounds: {', '.join(f'{x:.2f}' for x in xs)})", flush=True)  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
