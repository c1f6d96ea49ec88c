"""`ltdm command`: the services and states of running nodes over real DDS, without the ros2 CLI.

The nodes run as ``ltdm up sim`` runs them (``up.Composition``, lock-step sim + controller),
spun in a thread of this process; each ``ltdm command`` is its own node in its own context.
"""

import io
import os
import sys
import threading

import pytest
from conftest import wait_for

from ltdm_bringup import cli, command, up

pytest.importorskip("mujoco")
pytestmark = pytest.mark.ros


def run(*argv, timeout=30.0):
    """``ltdm command ARGV`` (through ``ltdm``'s main, as the shell runs it): (status, stdout)."""
    out = io.StringIO()
    status = command.main([*argv, "--timeout", str(timeout)], out=out)
    return status, out.getvalue().strip()


def test_without_nodes_it_says_what_is_missing_and_exits_3(capsys):
    assert command.main(["start", "--timeout", "0.5"]) == command.NO_ANSWER
    err = capsys.readouterr().err
    assert "no node offers /ltdm/experiment/start" in err and "ROS_DOMAIN_ID=" in err
    assert command.main(["status", "--timeout", "0.5"]) == command.NO_ANSWER
    assert "no experiment or driver state" in capsys.readouterr().err
    # an option between the action and the line (it was "unrecognized arguments: iterations 2")
    assert command.main(["send", "--timeout", "0.5", "iterations 2"]) == command.NO_ANSWER
    assert "unrecognized" not in capsys.readouterr().err


def test_bad_arguments_exit_2(capsys):
    assert command.main(["send"]) == command.USAGE
    assert "send needs the line" in capsys.readouterr().err
    assert command.main(["start", "now"]) == command.USAGE
    assert command.main(["fly"]) == command.USAGE
    assert command.main(["status", "--timeout", "0"]) == command.USAGE
    assert command.main(["status", "--timeout", "inf"]) == command.USAGE
    assert cli.main(["command", "start", "now"]) == command.USAGE  # through `ltdm`


def test_an_experiment_started_paused_estopped_and_reset_from_the_shell(ros_context, tmp_path, monkeypatch):
    params = up.node_parameters(
        "sim",
        {"iterations": "50", "log_dir": str(tmp_path)},
        [
            "trajectory.duration=8.0",
            "trajectory.fraction=0.5",
            "experiment.return_duration=0.2",
            "ltdm_controller:autostart=false",
        ],
    )
    comp = up.Composition("sim", params, context=ros_context)
    stop = threading.Event()
    spinner = threading.Thread(target=comp.spin, kwargs={"stop": stop, "timeout": 600}, daemon=True)
    spinner.start()
    try:
        status, text = run("status")
        assert status == 0 and "experiment: idle" in text and "driver: enabled" in text, text
        # `ltdm command status | true`: the reader gone, the status of a SIGPIPE'd command, no
        # traceback (`command` has a parser of its own, outside ltdm's handler: it exited 1)
        r, w = os.pipe()
        os.close(r)
        with open(w, "w", buffering=1) as gone:
            monkeypatch.setattr(sys, "stdout", gone)
            assert cli.main(["command", "status", "--timeout", "30"]) == 141
            monkeypatch.undo()
        status, text = run("start")
        assert status == 0 and text.startswith("started: iteration 0 of 50"), text
        status, text = run("start")  # the controller refuses: the reason, status 1
        assert status == 1 and text, text
        status, text = run("send", "iterations 40")
        assert status == 0 and "sent 'iterations 40'" in text, text
        deadline = 60
        assert wait_for(lambda: comp.controller.core.values["experiment.iterations"] == 40, deadline)
        status, text = run("send", "iterations", "45")  # unquoted, as a shell splits it
        assert status == 0 and "sent 'iterations 45'" in text, text
        assert wait_for(lambda: comp.controller.core.values["experiment.iterations"] == 45, deadline)
        status, text = run("pause")
        assert status == 0 and comp.phase == "paused", (text, comp.phase)
        status, text = run("estop")
        assert status == 0 and comp.hardware.core.state == "estop", text
        status, text = run("enable")
        assert status == 1 and "cannot enable in state estop" in text, text
        status, text = run("reset-estop")
        assert status == 0 and "e-stop reset" in text, text
        status, text = run("enable")
        assert status == 0 and comp.hardware.core.state == "enabled", text
        status, text = run("status")
        assert status == 0 and "experiment: paused " in text and "driver: enabled" in text, text
        status, text = run("stop")
        assert status == 0 and wait_for(lambda: comp.phase == "stopped", deadline), (text, comp.phase)
    finally:
        stop.set()
        spinner.join(60)
        comp.destroy()


def test_send_waits_for_the_controller_not_for_any_listener(ros_context, capsys):
    """A recorder on the command topic is no controller: the volatile line would be lost."""
    import rclpy
    from ltdm_msgs_py.ros import qos_profile
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import String

    from ltdm_msgs_py import topics

    recorder = rclpy.create_node("a_recorder", context=ros_context)
    recorder.create_subscription(
        String, topics.EXPERIMENT_COMMAND.name, lambda m: None, qos_profile(topics.EXPERIMENT_COMMAND.qos)
    )
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(recorder)
    spinner = threading.Thread(target=lambda: [ex.spin_once(0.05) for _ in range(60)], daemon=True)
    spinner.start()
    try:
        assert command.main(["send", "start", "--timeout", "1.5"]) == command.NO_ANSWER
        assert f"{up.CONTROLLER_NODE} does not listen on" in capsys.readouterr().err
    finally:
        spinner.join(10)
        ex.shutdown()
        recorder.destroy_node()


def test_send_refuses_a_controller_it_cannot_reach_and_does_not_say_sent(ros_context, capsys):
    """A subscription in the controller's name that this command's reliable volatile writer can
    never match (it asks transient_local durability): the graph shows it, so `send` published
    the line, ``wait_for_all_acked`` with no reader matched returned at once and it said
    "sent" for a line nobody got. Now it waits for the match, and says why it never came."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String

    from ltdm_msgs_py import topics

    got = []
    ctl = rclpy.create_node(up.CONTROLLER_NODE, context=ros_context)
    qos = QoSProfile(
        depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
    )
    ctl.create_subscription(String, topics.EXPERIMENT_COMMAND.name, got.append, qos)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(ctl)
    stop = threading.Event()

    def spin():
        while not stop.is_set():
            ex.spin_once(0.05)

    spinner = threading.Thread(target=spin, daemon=True)
    spinner.start()
    try:
        assert command.main(["send", "start", "--timeout", "3"]) == command.NO_ANSWER
        err = capsys.readouterr().err
        assert "with a QoS this command cannot reach (reliable, transient_local)" in err, err
        assert "sent" not in err and not got
    finally:
        stop.set()
        spinner.join(10)
        ex.shutdown()
        ctl.destroy_node()
