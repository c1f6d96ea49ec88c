"""Each node's console-script main(): starts, appears on the ROS graph, and exits cleanly on
Ctrl-C (SIGINT) and on SIGTERM (what launch sends after SIGINT, and what systemd sends)."""

import os
import signal
import subprocess
import sys

import pytest
from conftest import assert_clean_exit, kill_leftovers, spin_until

pytestmark = pytest.mark.ros

NODES = [
    ("ltdm_sim.sim_node", "/ltdm/joint_states"),
    ("ltdm_driver.driver_node", "/ltdm/joint_states"),
    ("ltdm_control.controller_node", "/ltdm/tension_command"),
]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["sigint", "sigterm"])
@pytest.mark.parametrize("module, topic", NODES)
def test_main_starts_publishes_and_stops_on_signal(module, topic, sig, ros_context):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    env = dict(os.environ)
    proc = subprocess.Popen(
        [sys.executable, "-P", "-m", module, "--ros-args", "-p", "record.enabled:=false"]
        if "controller" in module
        else [sys.executable, "-P", "-m", module],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    probe = rclpy.create_node("main_probe", context=ros_context)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(probe)
    try:
        up = spin_until(
            ex, lambda: probe.count_publishers(topic) > 0 or proc.poll() is not None, timeout=120.0
        )
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        assert up, f"{module} never published {topic}"
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=60)
        assert_clean_exit(proc, err)
    finally:
        kill_leftovers(proc)
        ex.shutdown()
        probe.destroy_node()


def test_freeze_startup_heap_takes_the_heap_out_of_full_collections():
    """After it, a full collection has (almost) nothing of the start-up heap left to scan."""
    import gc

    from ltdm_msgs_py.ros import freeze_startup_heap

    garbage = [[i] for i in range(200_000)]  # a large long-lived heap, as a node's start-up leaves
    try:
        assert freeze_startup_heap() >= len(garbage)
        assert gc.get_freeze_count() >= len(garbage)
        before = len(gc.get_objects(generation=2))
        assert before < len(garbage) // 10, before  # frozen objects are in no generation
    finally:
        gc.unfreeze()
        del garbage


def test_a_node_main_refuses_a_typo_in_its_section_of_a_shared_params_file(tmp_path, ros_context):
    """``controller_node --ros-args --params-file`` with a misspelt key in its section stops with
    the key's name (rclpy alone would ignore it and run on the default); ``sim_node`` on the
    same file (its own section, a ``/**`` one) starts."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    params = tmp_path / "shared.yaml"
    params.write_text(
        "/**:\n  ros__parameters:\n    use_sim_time: false\n"
        "ltdm_sim:\n  ros__parameters:\n    substeps: 2\n"
        "ltdm_controller:\n  ros__parameters:\n    record.enabled: false\n    experiment.iteratons: 1\n"
    )

    def start(module):
        return subprocess.Popen(
            [sys.executable, "-P", "-m", module, "--ros-args", "--params-file", str(params)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )

    ctl = start("ltdm_control.controller_node")
    sim = start("ltdm_sim.sim_node")
    probe = rclpy.create_node("typo_probe", context=ros_context)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(probe)
    try:
        err = ctl.communicate(timeout=120)[1]
        assert ctl.returncode != 0, err[-2000:]
        assert "/ltdm_controller: unknown parameter(s) experiment.iteratons" in err, err[-2000:]
        assert spin_until(
            ex, lambda: probe.count_publishers("/ltdm/joint_states") > 0 or sim.poll() is not None, 120
        )
        assert sim.poll() is None, sim.communicate()[1][-2000:]
        sim.send_signal(signal.SIGINT)
        assert_clean_exit(sim, sim.communicate(timeout=60)[1])
    finally:
        kill_leftovers(ctl, sim)
        ex.shutdown()
        probe.destroy_node()
