"""`ltdm up sim|arm` and the launch files: same parameters, same arguments, clean start and shutdown."""

import ast
import os
import py_compile
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_clean_exit, kill_leftovers, reset_estop_when_ready, spin_until, wait_for

from ltdm_bringup import BringupError, up
from ltdm_msgs_py import arm, wire

pytest.importorskip("mujoco")

LAUNCH = Path(up.__file__).resolve().parents[1] / "launch"
#: A short experiment for the subprocess runs (0.3 s trials, quick return).
SHORT = [
    "--set",
    "trajectory.duration=1.0",
    "--set",
    "trajectory.fraction=0.3",
    "--set",
    "experiment.return_duration=0.3",
    "--set",
    "experiment.settle_time=0.2",
]


# ----------------------------------------------------------------------------- parameters


def test_yaml_then_launch_arguments_then_set_with_checked_values(tmp_path):
    p = up.node_parameters(
        "sim",
        {"controller": "pid", "iterations": "4", "payload": "0.5", "log_dir": str(tmp_path)},
        ["ltdm_controller:pid.kp=3.5", "seed=7"],
    )
    sim, ctl = p[up.SIM_NODE], p[up.CONTROLLER_NODE]
    assert sim["mode"] == "lockstep" and sim["payload"] == 0.5 and sim["seed"] == 7  # YAML, arg, --set
    assert ctl["experiment.controller"] == "pid" and ctl["experiment.iterations"] == 4
    assert (
        ctl["record.enabled"] is True and ctl["record.dir"] == str(tmp_path) and ctl["record.payload"] == 0.5
    )
    assert ctl["pid.kp"] == 3.5 and ctl["use_sim_time"] is True and ctl["ee_source"] == "topic"
    assert isinstance(sim["payload"], float)  # coerced to the declared type (rclpy is strict)
    arm = up.node_parameters("arm", {"hub_address": "10.1.2.3:5000", "use_sim_time": "false"})
    assert arm[up.DRIVER_NODE]["hub_host"] == "10.1.2.3" and arm[up.DRIVER_NODE]["hub_port"] == 5000
    assert (
        arm[up.CONTROLLER_NODE]["ee_source"] == "model" and arm[up.CONTROLLER_NODE]["use_sim_time"] is False
    )
    for args, sets, reason in (
        ({"controller": "mpc"}, [], "'mpc' is not one of"),
        ({"iterations": "0"}, [], "below the minimum"),
        ({"bogus": "1"}, [], "unknown launch argument"),
        ({"payload": "heavy"}, [], "expected a mass"),
        ({}, ["nosuch=1"], "no node of 'sim' has a parameter 'nosuch'$"),
        ({}, ["experiment.iteratons=3"], r"'experiment.iteratons' \(did you mean experiment.iterations\?\)"),
        ({}, ["ltdm_driver:hub_port=1"], "no node 'ltdm_driver'"),
        ({}, ["payload"], "expected \\[node:\\]param=value"),
        ({"use_sim_time": "maybe"}, [], "expected true or false"),
    ):
        with pytest.raises(BringupError, match=reason):
            up.node_parameters("sim", args, sets)
    with pytest.raises(BringupError, match="port 'x' is not a number"):
        up.node_parameters("arm", {"hub_address": "h:x"})
    bad = tmp_path / "bad.yaml"
    bad.write_text("ltdm_sim:\n  ros__parameters:\n    substeps: 0\n")
    with pytest.raises(BringupError, match="ltdm_sim: substeps: 0 is below the minimum"):
        up.node_parameters("sim", params_file=bad)
    assert up.main_up(["sim", "controller:=mpc"]) == 2


def test_launch_files_compile_and_declare_the_same_arguments():
    for mode in up.MODES:
        path = LAUNCH / f"{mode}.launch.py"
        py_compile.compile(str(path), doraise=True)
        tree = ast.parse(path.read_text())
        declared = {}
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and getattr(node.func, "id", "") == "DeclareLaunchArgument":
                kw = {k.arg: k.value.value for k in node.keywords if isinstance(k.value, ast.Constant)}
                declared[node.args[0].value] = kw.get("default_value")
        assert tuple(declared) == (*up.ARG_NAMES, up.PROCESSES_ARG.name), (mode, declared)
        for a in (*up.LAUNCH_ARGS, up.PROCESSES_ARG):
            assert declared[a.name] == a.default[mode], (mode, a.name)
        src = path.read_text()
        nodes = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, "id", "") == "Node"]
        # processes:=two: a node that exits (a refused argument, a crash) ends the launch, not
        # only itself (the other ran on, and the launch with it, until Ctrl-C)
        assert len(nodes) == 2 and all(
            any(k.arg == "on_exit" and getattr(k.value.func, "id", "") == "Shutdown" for k in n.keywords)
            for n in nodes
        ), mode
        assert f'MODE = "{mode}"' in src and "launch_overrides" in src
        assert "up.one_process(" in src and "up.launch_command(MODE, args, config, executable=ltdm)" in src
        assert up.config_path(mode).exists()


def test_the_launch_files_one_process_command_is_ltdm_up_on_the_same_parameters(tmp_path):
    cfg = up.config_path("arm")
    args = {"hub_address": "127.0.0.1:47999", "iterations": "2", "controller": "", "log_dir": ""}
    cmd = up.launch_command("arm", args, cfg)
    assert cmd == [
        sys.executable, "-m", "ltdm_bringup.up", "arm", "--keep-ros-env", "--params-file", str(cfg),
        "hub_address:=127.0.0.1:47999", "iterations:=2",
    ]  # fmt: skip
    assert up.launch_command("arm", args, cfg, executable="/ws/lib/ltdm_bringup/ltdm")[:4] == [
        "/ws/lib/ltdm_bringup/ltdm", "up", "arm", "--keep-ros-env",
    ]  # fmt: skip
    assert up.one_process("one") and up.one_process(" One ") and not up.one_process("two")
    with pytest.raises(BringupError, match="processes:=three"):
        up.one_process("three")
    with pytest.raises(BringupError, match="unknown launch argument"):
        up.launch_command("arm", {"bogus": "1"})
    with pytest.raises(BringupError, match="payload"):
        up.launch_command("sim", {"payload": "heavy"})

    def printed(command):
        res = subprocess.run(command, cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, res.stderr[-2000:]
        return res.stdout

    # the same parameters as ``ltdm up arm`` with the same arguments
    assert printed([*cmd, "--print-params"]) == printed(
        _up("arm", "hub_address:=127.0.0.1:47999", "iterations:=2", "--print-params")
    )


# ----------------------------------------------------------------------------- running


def _env():
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _up(*args):
    return [sys.executable, "-m", "ltdm_bringup.up", *args]


def test_up_sim_runs_an_experiment_to_a_log_that_analyze_reads(tmp_path):
    from ltdm_control.analysis import analyze

    logs = tmp_path / "logs"
    cmd = _up("sim", "iterations:=1", f"log_dir:={logs}", "--until-done", "--timeout", "240", *SHORT)
    res = subprocess.run(cmd, cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    files = list(logs.glob("*.mcap"))
    assert len(files) == 1, res.stderr[-2000:]
    run = analyze(files[0]).runs[0]
    from ltdm_control.build import build_trajectory, control_model

    n = len(build_trajectory({"trajectory.duration": 1.0, "trajectory.fraction": 0.3}, control_model()).t)
    assert run.name == "ddilc" and len(run.metrics) == 1 and run.metrics[0].samples == n
    assert "iteration 0: mean" in res.stderr


def test_node_mains_as_two_processes_from_one_params_file_run_an_experiment(ros_context, tmp_path):
    """The launch files' deployment without ``launch``: sim_node and controller_node as two
    processes, on the params file ``ltdm up --print-params`` writes. The lock-step loop runs across
    processes (use_sim_time on the sim's /clock), every period of both trials is answered and
    logged, and both nodes stop cleanly on SIGINT."""
    from ltdm_control.analysis import analyze
    from ltdm_control.build import build_trajectory, control_model
    from ltdm_msgs_py.ros import qos_profile
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import String

    from ltdm_msgs_py import topics

    logs = tmp_path / "logs"
    printed = subprocess.run(
        _up("sim", "iterations:=2", f"log_dir:={logs}", "--print-params", *SHORT),
        cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert printed.returncode == 0, printed.stderr[-2000:]
    params = tmp_path / "params.yaml"
    params.write_text(printed.stdout)
    procs = [
        subprocess.Popen(
            [sys.executable, "-P", "-m", module, "--ros-args", "--params-file", str(params)],
            cwd=tmp_path,
            env=_env(),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        for module in ("ltdm_sim.sim_node", "ltdm_control.controller_node")
    ]
    probe = __import__("rclpy").create_node("two_process_probe", context=ros_context)
    states = []
    probe.create_subscription(
        String, topics.EXPERIMENT_STATE.name, lambda m: states.append(m.data),
        qos_profile(topics.EXPERIMENT_STATE.qos),
    )  # fmt: skip
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(probe)
    errs = []
    try:
        done = spin_until(
            ex,
            lambda: any(s.startswith("done") for s in states) or any(p.poll() is not None for p in procs),
            timeout=240.0,
        )
        assert all(p.poll() is None for p in procs), [p.communicate()[1][-2000:] for p in procs]
        assert done, states
        for p in procs:
            p.send_signal(signal.SIGINT)
        errs = [p.communicate(timeout=60)[1] for p in procs]
    finally:
        kill_leftovers(*procs)
        ex.shutdown()
        probe.destroy_node()
    for p, err in zip(procs, errs, strict=True):
        assert_clean_exit(p, err)
    # the probe's reader (latched, keep-last 1) may match the controller's writer after the
    # first 0.3 s trial (it failed so with ['returning 1', 'running 1', 'done 2']): both trials
    # are shown by the log's, every period of each
    assert "done 2" in states, states
    (path,) = logs.glob("*.mcap")
    run = analyze(path).runs[0]
    n = len(build_trajectory({"trajectory.duration": 1.0, "trajectory.fraction": 0.3}, control_model()).t)
    assert run.name == "ddilc" and [m.samples for m in run.metrics] == [n, n]


def test_up_sim_shuts_down_cleanly_on_ctrl_c(tmp_path):
    from ltdm_control.logread import read_log

    logs = tmp_path / "logs"
    cmd = _up("sim", "iterations:=50", f"log_dir:={logs}", *SHORT)
    proc = subprocess.Popen(cmd, cwd=tmp_path, env=_env(), stderr=subprocess.PIPE, text=True)
    try:
        seen = []
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:  # wait for the first completed trial
            line = proc.stderr.readline()
            if not line:
                break
            seen.append(line)
            if "iteration 0: mean" in line:
                break
        assert any("iteration 0: mean" in s for s in seen), "".join(seen)[-2000:]
        proc.send_signal(signal.SIGINT)
        rest = proc.communicate(timeout=60)[1]
    finally:
        kill_leftovers(proc)
    assert_clean_exit(proc, rest)
    (path,) = logs.glob("*.mcap")
    log = read_log(path)
    assert not log.truncated, rest[-3000:]  # closed with its summary section
    assert len(log.complete_trials()) >= 1


def _arm_on_emulator(ros_context, hub, direct, iterations, log_dir):
    """``ltdm up arm``'s composition (1 s trials, --enable) on the hub emulator ``hub``, the
    driver's feedback watchdog and late-feedback guard wider than ``arm.yaml``'s hardware values
    (0.1 s, 100 late in 1000): a loaded VM's stalls must not fault the driver (and drop
    ``--enable``) in tests that are not about those guards. Its logs go to ``log_dir`` (the
    default, ``ltdm_logs`` in the working directory, would fill the checkout)."""
    host, port = hub.address
    sets = ["trajectory.duration=1.0", "ltdm_driver:late_limit=1000", "ltdm_driver:feedback_timeout_s=0.5"]
    args = {"hub_address": f"{host}:{port}", "iterations": str(iterations), "log_dir": str(log_dir)}
    params = up.node_parameters("arm", args, sets)
    return up.Composition("arm", params, context=ros_context, enable=True, direct=direct)


@pytest.mark.parametrize("direct", [True, False], ids=["in-process", "via-topics"])
def test_up_arm_reaches_the_hub_emulator_and_closes_the_loop(ros_context, tmp_path, direct, frozen_heap):
    """``ltdm up arm``: by default the controller commands the driver from the driver's cycle
    (no DDS in the loop); ``--via-topics`` over the state and command topics."""
    from ltdm_driver.safety import State
    from ltdm_sim.hub_emulator import HubConfig, HubEmulator

    hub = HubEmulator(None, HubConfig(command_timeout_s=0.2)).start()
    comp = None
    try:
        comp = _arm_on_emulator(ros_context, hub, direct, 1, tmp_path)
        ctl = comp.controller.core
        ex = comp.executor
        assert ctl.values["direct_driver"] is direct
        assert (comp.hardware.core.controller is not None) is direct
        assert spin_until(
            ex, lambda: (comp._maybe_enable(), comp.hardware.core.state)[1] is State.ENABLED, 30
        )
        n0 = ctl.steps
        assert spin_until(ex, lambda: ctl.steps > n0 + 50, timeout=30.0)
        assert (ctl.assembler.assembled > 0) is not direct  # the topics' states: only via topics
        assert comp.phase == "idle" and ctl.values["ee_source"] == "model"
        if not direct:  # the commands on the topic carry the local term: the driver applied them
            counters = comp.hardware.core.counters
            assert spin_until(ex, lambda: counters["commands_submitted"] > 50, timeout=30.0)
            assert counters["commands_rejected"] == 0

        # the hub got the controller's tensions (with the driver's enable flag), not only pretension
        def enabled_holding():
            return any(
                r.command.flags & wire.FLAG_ENABLE and (r.command.tensions > arm.MIN_TENSION + 1e-6).any()
                for r in list(hub.received)
            )

        assert spin_until(ex, enabled_holding, timeout=30.0)
    finally:
        if comp is not None:
            comp.destroy()
        hub.stop()


def test_launch_files_one_process_arm_is_enabled_by_service_and_stops_on_sigint(
    ros_context, tmp_path, frozen_heap
):
    """What ``arm.launch.py`` runs by default (``processes:=one``), as a process against the hub
    emulator: the operator's ``/ltdm/enable`` lets the controller's tensions through (seen on
    ``/ltdm/tension_applied`` and at the hub), and SIGINT (launch's shutdown) ends it cleanly,
    the hub's last command no longer enabled."""
    from ltdm_msgs_py.ros import qos_profile
    from ltdm_sim.hub_emulator import HubConfig, HubEmulator
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState
    from std_srvs.srv import SetBool

    from ltdm_msgs_py import topics

    hub = HubEmulator(None, HubConfig(command_timeout_s=0.5)).start()
    host, port = hub.address
    cmd = up.launch_command("arm", {"hub_address": f"{host}:{port}"}, up.config_path("arm"))
    proc = subprocess.Popen(
        cmd, cwd=tmp_path, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )
    probe = __import__("rclpy").create_node("launch_probe", context=ros_context)
    applied = []
    probe.create_subscription(
        JointState, topics.TENSION_APPLIED.name, applied.append, qos_profile(topics.TENSION_APPLIED.qos)
    )
    enable = probe.create_client(SetBool, topics.SRV_ENABLE[0])
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(probe)
    err = ""
    try:
        assert spin_until(ex, lambda: enable.service_is_ready() or proc.poll() is not None, 120)
        assert proc.poll() is None, proc.communicate()[1][-2000:]

        def enabled():  # refused until the hub's first feedback: ask again
            fut = enable.call_async(SetBool.Request(data=True))
            assert spin_until(ex, fut.done, 30)
            return fut.result().success

        assert spin_until(ex, enabled, 60)
        seen = {"applied": False, "hub": False}

        def holding():  # the controller's tensions, told to the hub (applied) and received there
            seen["applied"] |= any(
                (np.asarray(m.effort) > arm.MIN_TENSION + 1e-6).any() for m in applied[-50:]
            )
            seen["hub"] |= any(
                r.command.flags & wire.FLAG_ENABLE and (r.command.tensions > arm.MIN_TENSION + 1e-6).any()
                for r in list(hub.received)[-200:]
            )
            return seen["applied"] and seen["hub"]

        assert spin_until(ex, holding, 60), (seen, len(applied), list(hub.received)[-1:])
        proc.send_signal(signal.SIGINT)
        err = proc.communicate(timeout=60)[1]
    finally:
        kill_leftovers(proc)
        ex.shutdown()
        probe.destroy_node()
        hub.stop()
    assert_clean_exit(proc, err)
    last = list(hub.received)[-1].command
    assert not last.flags & wire.FLAG_ENABLE  # stopped: the last command is not enabled


def test_up_arm_enable_is_dropped_when_the_driver_faults_or_is_estopped_first(ros_context, frozen_heap):
    """--enable enables once, at the first feedback; after an e-stop that came first, the
    operator's reset leads back to CONNECTED, never straight to ENABLED."""
    from ltdm_driver.safety import State
    from ltdm_sim.hub_emulator import HubConfig, HubEmulator

    hub = HubEmulator(None, HubConfig(command_timeout_s=0.2))
    hub.press_estop()  # the hub's button is down before the driver connects
    hub.start()
    comp = None
    try:
        host, port = hub.address
        params = up.node_parameters("arm", {"hub_address": f"{host}:{port}"}, ["trajectory.duration=1.0"])
        comp = up.Composition("arm", params, context=ros_context, enable=True)
        core, ex = comp.hardware.core, comp.executor
        assert spin_until(ex, lambda: (comp._maybe_enable(), core.state)[1] is State.ESTOP, 30)
        comp._maybe_enable()
        assert not comp.enable  # dropped, with a warning
        hub.release_estop()
        reset_estop_when_ready(
            core, wait=lambda pred, t: spin_until(ex, lambda: (comp._maybe_enable(), pred())[1], t)
        )
        n = len(hub.received)
        assert spin_until(ex, lambda: (comp._maybe_enable(), len(hub.received) > n + 200)[1], 30)
        assert core.state is State.CONNECTED  # not enabled behind the operator's back
    finally:
        if comp is not None:
            comp.destroy()
        hub.stop()


def _enabled_and_started(comp):
    """Enable ``comp``'s arm, wait until the controller knows it, start the experiment:
    (controller node, executor, driver core, controller core)."""
    from ltdm_driver.safety import State

    node, ex, driver = comp.controller, comp.executor, comp.hardware.core
    ctl = node.core
    assert spin_until(ex, lambda: (comp._maybe_enable(), driver.state)[1] is State.ENABLED, 30)
    assert spin_until(ex, lambda: ctl.hardware == "enabled", 30)
    with node._lock:
        ctl.command("start")
    return node, ex, driver, ctl


@pytest.mark.parametrize("direct", [True, False], ids=["in-process", "via-topics"])
def test_up_arm_an_estop_at_the_hub_pauses_the_experiment_unlearned(
    ros_context, frozen_heap, direct, tmp_path
):
    """The hub's e-stop button mid-experiment: the driver goes to ESTOP (the pretension), and
    the controller pauses, from the driver's own state in its cycle or from the state topic;
    resume is refused until the arm is enabled again. It used to run on, learning from a held arm."""
    from ltdm_sim.hub_emulator import HubConfig, HubEmulator

    from ltdm_control import ControlError

    hub = HubEmulator(None, HubConfig(command_timeout_s=0.2)).start()
    comp = None
    try:
        comp = _arm_on_emulator(ros_context, hub, direct, 2, tmp_path)
        node, ex, driver, ctl = _enabled_and_started(comp)
        assert spin_until(ex, lambda: comp.phase in ("returning", "running"), 30), comp.phase
        hub.press_estop()
        assert spin_until(ex, lambda: comp.phase == "paused", 30), (comp.phase, ctl.hardware)
        assert ctl.hardware == "estop" and ctl.session.controller.iteration == 0
        with node._lock, pytest.raises(ControlError, match="not enabled .driver state 'estop'."):
            ctl.command("resume")
    finally:
        if comp is not None:
            comp.destroy()
        hub.stop()


@pytest.mark.parametrize("direct", [True, False], ids=["in-process", "via-topics"])
def test_up_arm_a_hub_gone_quiet_pauses_the_experiment_and_the_log_says_why(
    ros_context, frozen_heap, direct, tmp_path
):
    """The hub stops answering mid-trial (unplugged, crashed): the driver's watchdog faults it.
    In the driver's cycle the controller is called only with fresh feedback, so it never saw
    the fault: the trial went on 'running', and the log said it ended at the shutdown. Now
    the controller pauses it (its poll timer reads the driver's state), and the log records
    the fault and why the trial was cut short."""
    from ltdm_control.logread import read_log
    from ltdm_driver.safety import State
    from ltdm_sim.hub_emulator import HubConfig, HubEmulator

    hub = HubEmulator(None, HubConfig(command_timeout_s=0.2)).start()
    comp = None
    try:
        host, port = hub.address
        params = up.node_parameters(
            "arm",
            {"hub_address": f"{host}:{port}", "iterations": "2", "log_dir": str(tmp_path)},
            # a short way to the trial; the late-feedback guard off (a loaded machine's late
            # periods must not fault the driver before the hub goes quiet)
            [
                "trajectory.duration=20.0",
                "experiment.return_duration=0.2",
                "experiment.settle_time=0.0",
                "ltdm_driver:late_limit=1000",
            ],
        )
        comp = up.Composition("arm", params, context=ros_context, enable=True, direct=direct)
        node, ex, driver, ctl = _enabled_and_started(comp)
        assert spin_until(ex, lambda: comp.phase == "running", 60), comp.phase
        hub.stop()
        assert spin_until(ex, lambda: driver.state is State.FAULT, 30), driver.state
        assert spin_until(ex, lambda: comp.phase == "paused", 30), (comp.phase, ctl.hardware)
        assert ctl.hardware == "fault" and ctl.session.controller.iteration == 0
        path = ctl.recorder.path
    finally:
        if comp is not None:
            comp.destroy()
        hub.stop()
    log = read_log(path)
    assert [s for _, s in log.driver_states][-1] == "fault"
    (trial,) = log.trials
    assert trial.complete is False and trial.reason == "driver state 'fault'", trial.reason


def test_up_arm_in_process_goes_by_the_drivers_own_state_not_a_late_topic(ros_context, frozen_heap, tmp_path):
    """In the driver's cycle the controller reads the driver's state itself: a DRIVER_STATE
    message that lags it (here a stale 'connected' published by another node after the
    experiment started) must not pause the trial."""
    from ltdm_msgs_py.msgtypes import ros_types
    from ltdm_msgs_py.ros import qos_profile
    from ltdm_sim.hub_emulator import HubConfig, HubEmulator

    from ltdm_msgs_py import convert, topics

    hub = HubEmulator(None, HubConfig(command_timeout_s=0.2)).start()
    comp = probe = None
    try:
        comp = _arm_on_emulator(ros_context, hub, True, 2, tmp_path)
        node, ex, driver, _ = _enabled_and_started(comp)
        assert spin_until(ex, lambda: comp.phase in ("returning", "running"), 30), comp.phase
        T = ros_types()
        probe = __import__("rclpy").create_node("stale_state", context=ros_context)
        seen = []
        qos = qos_profile(topics.DRIVER_STATE.qos)
        probe.create_subscription(T.get(topics.DRIVER_STATE.type), topics.DRIVER_STATE.name, seen.append, qos)
        pub = probe.create_publisher(T.get(topics.DRIVER_STATE.type), topics.DRIVER_STATE.name, qos)
        ex.add_node(probe)
        assert spin_until(ex, lambda: pub.get_subscription_count() >= 2, 30)  # the controller's too
        pub.publish(convert.string_msg("connected", T))
        assert spin_until(ex, lambda: any(m.data == "connected" for m in seen), 30)
        n = node.core.steps
        assert spin_until(ex, lambda: node.core.steps > n + 100, 30)  # cycles after it
        assert comp.phase in ("returning", "running") and node.core.hardware == "enabled", comp.phase
    finally:
        if probe is not None:
            probe.destroy_node()
        if comp is not None:
            comp.destroy()
        hub.stop()


def test_composition_spin_keeps_its_checks_while_the_lockstep_loop_never_idles(ros_context, tmp_path):
    """The EventsExecutor runs the lock-step callbacks back to back (it never runs out of work);
    Composition.spin still honours its time-out and the stop event within a few check periods,
    and returns with --until-done right at the end of the experiment."""
    import threading

    params = up.node_parameters(
        "sim",
        {"iterations": "1", "log_dir": str(tmp_path)},
        ["trajectory.duration=8.0", "trajectory.fraction=0.3", "experiment.return_duration=0.2"],
    )
    comp = up.Composition("sim", params, context=ros_context)
    try:
        sim = comp.hardware.core
        done_at = []
        comp.controller.state_listeners.append(
            lambda text: done_at.append(sim.commands) if text.startswith("done") else None
        )
        assert comp.spin(timeout=0.3) == 3  # the time-out, with the loop running
        n0 = sim.commands
        t0 = time.monotonic()
        assert comp.spin(timeout=0.3) == 3
        took = time.monotonic() - t0
        assert 0.3 <= took < 10.0, took  # its time-out, then back (not a hang; no speed claim)
        assert sim.commands > n0  # it was stepping all along
        stop = threading.Event()
        threading.Timer(0.2, stop.set).start()
        t0 = time.monotonic()
        assert comp.spin(stop=stop, timeout=30) == 0  # the signal handler's event
        assert time.monotonic() - t0 < 30.0  # the event ended it (the trial runs 8 s more)
        assert comp.phase in ("returning", "running"), comp.phase  # the 8 s trial is not over yet
        assert comp.spin(until_done=True, timeout=120) == 0 and comp.phase == "done"
        assert comp.controller.core.recorder is None  # the log was closed at "done"
        # --until-done returned from the callback that ended the trial, not a check period later
        assert done_at == [sim.commands]
    finally:
        comp.destroy()


def test_the_controller_runs_at_the_sims_period_and_a_conflicting_one_is_refused(ros_context, tmp_path):
    """``period`` of the sim (or the driver's ``rate_hz``) sets the controller's
    ``control_period``: at 2 ms the trial has one sample per 2 ms of the path, each measurement
    one period (it ran the 1 ms path: every measurement a late period, half the samples
    skipped). A control_period given otherwise is refused with both numbers."""
    from ltdm_control.analysis import analyze

    period = 0.002
    params = up.node_parameters(
        "sim",
        {"iterations": "1", "log_dir": str(tmp_path)},
        [f"ltdm_sim:period={period}", "ltdm_sim:substeps=4", "trajectory.duration=1.0",
         "trajectory.fraction=0.3", "experiment.return_duration=0.2"],
    )  # fmt: skip
    assert params[up.CONTROLLER_NODE]["control_period"] == period
    arm_params = up.node_parameters("arm", {}, ["ltdm_driver:rate_hz=500"])
    assert arm_params[up.CONTROLLER_NODE]["control_period"] == pytest.approx(0.002)
    # over the topics the driver's states come every publish_every-th cycle; in its cycle, every one
    every = up.node_parameters("arm", {}, ["ltdm_driver:publish_every=4"])
    assert every[up.CONTROLLER_NODE]["control_period"] == pytest.approx(0.004)
    up.sync_control_period("arm", every, direct=True)
    assert every[up.CONTROLLER_NODE]["control_period"] == pytest.approx(0.001)
    slow = ["ltdm_driver:rate_hz=8", "ltdm_driver:command_timeout_s=1.0", "ltdm_driver:late_after_s=0.5"]
    with pytest.raises(BringupError, match="rate_hz gives control_period 0.125 s: .*above the maximum"):
        up.node_parameters("arm", {}, [*slow, "ltdm_driver:feedback_timeout_s=1.0"])
    with pytest.raises(BringupError, match="control_period=0.001 s .*, but the ltdm_sim's period is 0.002 s"):
        up.node_parameters(
            "sim", {}, [f"ltdm_sim:period={period}", "ltdm_sim:substeps=4", "control_period=0.001"]
        )
    comp = up.Composition("sim", params, context=ros_context)
    try:
        assert comp.controller.core.session.dt == period
        assert comp.spin(until_done=True, timeout=240) == 0 and comp.phase == "done"
        session = comp.controller.core.session
        assert session.skipped == 0
    finally:
        comp.destroy()
    (log,) = tmp_path.glob("*.mcap")
    (m,) = analyze(log).runs[0].metrics
    assert m.samples == int(round(0.3 * 1.0 / period)) + 1  # the path's 30 %, one sample a period


def test_until_done_ends_with_status_2_when_the_autostart_is_refused(ros_context, tmp_path):
    """A state file at the last iteration: the controller refuses its autostart and holds the
    arm; ``--until-done`` said nothing and waited for ever (only --timeout ended it). It now
    ends with 2 and the controller's reason."""
    state = tmp_path / "ddilc.npz"
    sets = [s for s in SHORT if s != "--set"] + [f"ltdm_controller:experiment.state_file={state}"]
    params = up.node_parameters("sim", {"iterations": "1", "log_dir": str(tmp_path)}, sets)
    comp = up.Composition("sim", params, context=ros_context)
    try:
        assert comp.spin(until_done=True, timeout=120) == 0 and comp.phase == "done"
    finally:
        comp.destroy()
    assert state.exists() and comp.controller.core.autostart_refused == ""
    args = [f"log_dir:={tmp_path}", "iterations:=1", *SHORT, "--set", sets[-1]]
    res = subprocess.run(
        _up("sim", *args, "--until-done", "--timeout", "120"),
        cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert res.returncode == 2, res.stderr[-2000:]
    assert "ltdm: error: autostart refused: all 1 iterations done" in res.stderr, res.stderr[-2000:]
    assert "--until-done: nothing to wait for" in res.stderr


def test_a_second_ctrl_c_while_the_controller_closes_still_takes_the_driver_down(
    ros_context, tmp_path, frozen_heap, monkeypatch
):
    """A concurrency review: a KeyboardInterrupt (the second Ctrl-C) out of the controller's
    destroy skipped the driver's: the arm stayed enabled, the driver's cycle sending its last
    command with FLAG_ENABLE. Every node is destroyed now, and the interrupt raised after."""
    from ltdm_driver.safety import State
    from ltdm_sim.hub_emulator import HubConfig, HubEmulator

    hub = HubEmulator(None, HubConfig(command_timeout_s=0.2)).start()
    try:
        comp = _arm_on_emulator(ros_context, hub, True, 1, tmp_path)
        ex = comp.executor
        assert spin_until(
            ex, lambda: (comp._maybe_enable(), comp.hardware.core.state)[1] is State.ENABLED, 30
        )

        def second_ctrl_c():
            raise KeyboardInterrupt

        monkeypatch.setattr(comp.controller, "destroy_node", second_ctrl_c)
        driver = comp.hardware.core
        with pytest.raises(KeyboardInterrupt):
            comp.destroy()
        assert driver.state is not State.ENABLED and comp.nodes == []
        # the hub's last command is without FLAG_ENABLE, as a clean stop sends, and the driver's
        # cycle has stopped (its thread joined: nothing more is sent)
        assert wait_for(lambda: not hub.received[-1].command.flags & wire.FLAG_ENABLE), hub.received[-1]
        assert driver._thread is None or not driver._thread.is_alive()
    finally:
        hub.stop()


def test_destroy_waits_for_a_callback_the_multi_threaded_executor_runs(ros_context, tmp_path):
    """rclpy's MultiThreadedExecutor.shutdown returned at once (this rclpy): a callback still
    running then used its node after destroy_node. destroy() waits for it."""
    import threading

    params = up.node_parameters(
        "sim", {"iterations": "1", "log_dir": str(tmp_path)}, ["trajectory.duration=1.0"]
    )
    comp = up.Composition("sim", params, context=ros_context, executor="multi", threads=2)
    started, finished = threading.Event(), threading.Event()

    def slow():
        if started.is_set():
            return
        started.set()
        time.sleep(0.5)  # a callback that takes a while (the thing under test, not a wait)
        comp.hardware.get_name()  # its node is still there
        finished.set()

    comp.hardware.create_timer(0.01, slow)
    spinner = threading.Thread(target=comp.executor.spin, daemon=True)
    spinner.start()
    assert started.wait(30)
    comp.destroy()
    assert finished.is_set()
    spinner.join(10)
