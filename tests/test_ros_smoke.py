"""The test environment runs real ROS 2: two nodes exchange a JointState over DDS."""

import pytest
from conftest import spin_until

pytestmark = pytest.mark.ros


def test_two_nodes_exchange_joint_state_over_dds(ros_context):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState

    pub_node = rclpy.create_node("smoke_pub", context=ros_context)
    sub_node = rclpy.create_node("smoke_sub", context=ros_context)
    got = []
    pub = pub_node.create_publisher(JointState, "/ltdm_test/smoke", 10)
    sub_node.create_subscription(JointState, "/ltdm_test/smoke", got.append, 10)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(pub_node)
    ex.add_node(sub_node)
    msg = JointState(name=["a", "b"], position=[0.25, -1.5])

    def received():
        if not got:
            pub.publish(msg)
        return bool(got)

    assert spin_until(ex, received, timeout=30.0), "no JointState arrived over DDS"
    assert list(got[0].name) == ["a", "b"]
    assert list(got[0].position) == [0.25, -1.5]
    # Real DDS, not an intra-process shortcut: the subscription saw a remote publisher.
    assert sub_node.count_publishers("/ltdm_test/smoke") == 1
    ex.shutdown()
    pub_node.destroy_node()
    sub_node.destroy_node()


def test_an_rclpy_without_the_events_executor_gets_the_single_threaded_one():
    """Jazzy's rclpy before 7.1.4 has no ``rclpy.experimental`` (the EventsExecutor came in
    April 2025): the node mains and ``ltdm up`` failed with ModuleNotFoundError. Now they run
    on the SingleThreadedExecutor and say so once. (The missing module is made missing in a
    child process: ``sys.modules[name] = None`` is how Python marks an import that fails.)"""
    import subprocess
    import sys

    code = (
        "import sys; sys.modules['rclpy.experimental'] = None\n"
        "import rclpy\n"
        "from rclpy.executors import SingleThreadedExecutor\n"
        "from ltdm_msgs_py.ros import is_events_executor, make_executor\n"
        "ctx = rclpy.context.Context(); rclpy.init(context=ctx)\n"
        "a, b = make_executor('events', ctx), make_executor('events', ctx)\n"
        "assert type(a) is SingleThreadedExecutor and not is_events_executor(b), (a, b)\n"
        "a.shutdown(); b.shutdown(); rclpy.try_shutdown(context=ctx)\n"
    )
    r = subprocess.run([sys.executable, "-P", "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stderr.count("this rclpy has no EventsExecutor") == 1, r.stderr


def test_ltdm_up_takes_its_executor_from_LTDM_EXECUTOR_as_the_node_mains_do(monkeypatch):
    """The launch files' ``processes:=one`` runs ``ltdm up``, which cannot be given
    ``--executor`` there: the environment variable the node mains read chooses it too."""
    from ltdm_bringup.up import parse_args

    monkeypatch.setenv("LTDM_EXECUTOR", "single")
    assert parse_args(["sim"])[0].executor == "single"
    assert parse_args(["sim", "--executor", "multi"])[0].executor == "multi"
    monkeypatch.delenv("LTDM_EXECUTOR")
    assert parse_args(["sim"])[0].executor == "events"
    monkeypatch.setenv("LTDM_EXECUTOR", "turbo")  # argparse checks no default: said, naming it
    with pytest.raises(SystemExit) as exit_:
        parse_args(["sim"])
    assert exit_.value.code == 2


def test_a_second_test_run_claims_another_dds_domain_than_this_one():
    """Each run locks the domain it takes (tests/conftest.py): a random pick alone let two
    concurrent runs share one about one time in 90, and one run's tests commanded the other's
    nodes. A second run started now (this run holds its lock) must take another, never 42."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    here = Path(__file__).resolve().parent
    env = {k: v for k, v in os.environ.items() if k != "ROS_DOMAIN_ID"}
    code = "import os, sys; sys.path.insert(0, '.'); import conftest; print(os.environ['ROS_DOMAIN_ID'])"
    got = {
        subprocess.run(
            [sys.executable, "-P", "-c", code], cwd=here, env=env, capture_output=True, text=True, check=True,
            timeout=60,
        ).stdout.strip()
        for _ in range(3)
    }  # fmt: skip
    mine = os.environ["ROS_DOMAIN_ID"]
    assert mine not in got and "42" not in got and all(10 <= int(d) <= 99 for d in got), (mine, got)


def test_a_second_sigint_right_after_the_first_is_one_ctrl_c_and_a_later_one_interrupts():
    """`ros2 launch` run non-interactively forwards its group's SIGINT: each node got two at once,
    and the second raised KeyboardInterrupt inside a callback (FATAL tracebacks; a packaging
    review). One within the grace is the same Ctrl-C; one after it still interrupts at once."""
    import os
    import signal
    import time

    from ltdm_msgs_py.ros import stop_on_signals

    with stop_on_signals(grace=0.2) as stop:
        os.kill(os.getpid(), signal.SIGINT)
        os.kill(os.getpid(), signal.SIGINT)  # the forwarded one: ignored
        assert stop.is_set() and stop.signum == signal.SIGINT
        deadline = time.monotonic() + 0.3
        while time.monotonic() < deadline:  # past the grace (the behaviour under test)
            pass
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1.0)  # the handler runs here, at the latest
