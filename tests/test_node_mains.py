"""Each node's console-script main(): starts, appears on the ROS graph, and exits cleanly on
Ctrl-C (SIGINT) and on SIGTERM (what launch sends after SIGINT, and what systemd sends); and
refuses parameters it cannot take with one error line and status 2, as ``ltdm`` does."""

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
    from rcl_interfaces.msg import Log
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    probe = rclpy.create_node("main_probe", context=ros_context)
    # Its own start-up line on /rosout says that this process's node is up (its signal handlers
    # on): a publisher on the topic alone may be a participant of an earlier test still in the
    # graph (a SIGINT before the handlers killed the process, status -2).
    said = []
    rosout = QoSProfile(
        depth=100, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
    )
    probe.create_subscription(Log, "/rosout", said.append, rosout)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(probe)
    try:
        up = spin_until(
            ex,
            lambda: (
                (probe.count_publishers(topic) > 0 and any(" up" in m.msg or " on " in m.msg for m in said))
                or proc.poll() is not None
            ),
            timeout=120.0,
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
        assert_clean_exit(ctl, err, status=2)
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


def _console_script(name):
    """The installed console script ``name`` (next to this interpreter, as in .venv/bin/)."""
    path = os.path.join(os.path.dirname(sys.executable), name)
    if not os.access(path, os.X_OK):
        pytest.skip(f"no console script {path} (the packages are not installed in this environment)")
    return path


def _refusal(command, yaml_text, tmp_path):
    """Run the console script ``command`` on a parameter file; (status, stderr)."""
    params = tmp_path / "params.yaml"
    params.write_text(yaml_text)
    proc = subprocess.Popen(
        [_console_script(command), "--ros-args", "--params-file", str(params)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        err = proc.communicate(timeout=180)[1]
    finally:
        kill_leftovers(proc)
    return proc.returncode, err


@pytest.mark.parametrize(
    "command, yaml_text, line",
    [
        (
            "sim_node",
            "ltdm_sim:\n  ros__parameters:\n    substepz: 2\n",
            "sim_node: error: /ltdm_sim: unknown parameter(s) substepz (did you mean substeps?)",
        ),
        (
            "sim_node",
            "/**:\n  ros__parameters:\n    substeps: 0\n",
            "sim_node: error: substeps: ",
        ),
        (
            "driver_node",
            "ltdm_driver:\n  ros__parameters:\n    hub_prot: 47100\n",
            "driver_node: error: /ltdm_driver: unknown parameter(s) hub_prot (did you mean hub_port?)",
        ),
        (
            "driver_node",
            "ltdm_driver:\n  ros__parameters:\n    publish_every: 100\n",
            "driver_node: error: publish_every=100: ",
        ),
        (
            "controller_node",
            "ltdm_controller:\n  ros__parameters:\n    record.enabled: false\n    autostrat: true\n",
            "controller_node: error: /ltdm_controller: unknown parameter(s) autostrat (did you mean "
            "autostart?)",
        ),
        (
            "controller_node",
            "ltdm_controller:\n  ros__parameters:\n    record.enabled: false\n    ee_source: camera\n",
            "controller_node: error: ee_source",
        ),
    ],
    ids=["sim-typo", "sim-value", "driver-typo", "driver-together", "controller-typo", "controller-value"],
)
def test_a_node_refusing_its_parameters_says_so_in_one_line_and_exits_2(command, yaml_text, line, tmp_path):
    """A node started from its own command on a parameter file it refuses (a misspelt key, a
    value out of range, values that do not go together) prints one line ``<command>: error:
    <reason>`` on stderr, as ``ltdm`` does, and exits with status 2: no traceback, and nothing
    else on stderr (rclpy shut down without complaint)."""
    status, err = _refusal(command, yaml_text, tmp_path)
    assert status == 2 and "Traceback" not in err, (status, err[-3000:])
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(line), err[-2000:]


_SPIN = (
    "import sys\n"
    "import rclpy\n"
    "from ltdm_msgs_py.errors import ParameterError\n"
    "from ltdm_msgs_py.ros import spin_node\n"
    "def factory():\n"
    "    raise {exc}\n"
    "try:\n"
    "    spin_node(factory, [])\n"
    "except SystemExit as exc:\n"
    "    print(f'status {{exc.code}}, rclpy ok {{rclpy.ok()}}')\n"
    "    sys.exit(exc.code)\n"
)


def test_spin_node_shuts_rclpy_down_on_a_refusal_and_keeps_other_tracebacks():
    """spin_node: a refusal (an LtdmError while the node is built) ends with rclpy shut down
    before the one-line error and SystemExit(2); any other exception keeps its traceback."""

    def run(exc):
        code = _SPIN.format(exc=exc)
        return subprocess.run([sys.executable, "-P", "-c", code], capture_output=True, text=True, timeout=180)

    r = run("ParameterError('period: 0.5 is above 0.1')")
    assert r.returncode == 2, r.stderr[-2000:]
    assert r.stdout == "status 2, rclpy ok False\n", r.stdout
    assert r.stderr == "node: error: period: 0.5 is above 0.1\n", r.stderr[-2000:]
    r = run("RuntimeError('a bug, not a refusal')")
    assert r.returncode == 1 and r.stdout == "", r.stdout
    assert "Traceback" in r.stderr and "RuntimeError: a bug, not a refusal" in r.stderr, r.stderr[-2000:]


def test_a_lone_controller_node_refuses_direct_driver(tmp_path):
    """``controller_node`` on its own with ``direct_driver: true`` would wait forever for a driver
    in its process that nobody attaches: it refuses to start, saying why (``ltdm up arm`` sets
    the parameter itself, on the node it builds with the driver)."""
    status, err = _refusal(
        "controller_node",
        "ltdm_controller:\n  ros__parameters:\n    record.enabled: false\n    direct_driver: true\n"
        "    ee_source: model\n",
        tmp_path,
    )
    assert status == 2 and "Traceback" not in err, (status, err[-3000:])
    lines = err.strip().splitlines()
    assert len(lines) == 1, err[-2000:]
    assert lines[0].startswith(
        "controller_node: error: direct_driver: true takes the arm's state from a driver"
    )
    assert "ltdm up arm" in lines[0]
