"""Defects found in review of ``ltdm up`` and of the nodes' parameter handling, each pinned here.

A node started with ``--ros-args --params-file`` refuses a key of its own section it does not
declare (``ltdm up`` refuses the same file); ``ltdm up`` reads the ROS params files rclpy reads
(``/**`` and ``/*`` sections), parses ``--set`` as ``ltdm run`` does, runs the nodes'
cross-parameter checks for ``--print-params``, keeps ``direct_driver`` to the composition, and
tells an interruption of ``--until-done`` by its exit status.
"""

import re

import pytest
from ltdm_msgs_py.errors import ParameterError
from ltdm_msgs_py.params import Param, ParamSet

PSET = ParamSet(
    (
        Param("gain", "double", 1.0, "learning gain (1)", min=0.0, max=2.0),
        Param("experiment.iterations", "int", 10, "number of trials", min=1),
    )
)


# ----------------------------------------------------------------------------- declare_params


@pytest.mark.ros
def test_declare_params_refuses_an_unknown_key_of_the_nodes_own_section(ros_context, tmp_path):
    """A typo in the node's section is refused with the node's name and the nearest name; keys
    of another node's section, rclpy's own parameters and a ``/**`` section pass."""
    import rclpy
    from ltdm_msgs_py.ros import declare_params
    from rclpy.parameter import Parameter

    f = tmp_path / "p.yaml"
    f.write_text(
        "/**:\n  ros__parameters:\n    use_sim_time: true\n"
        "review_typo:\n  ros__parameters:\n    gain: 0.5\n    experiment.iteratons: 3\n"
        "review_other:\n  ros__parameters:\n    only.for.the.other: 1\n"
    )
    cli = ["--ros-args", "--params-file", str(f)]
    node = rclpy.create_node("review_typo", context=ros_context, cli_args=cli)
    try:
        with pytest.raises(ParameterError) as err:
            declare_params(node, PSET)
        msg = str(err.value)
        assert "/review_typo" in msg and "experiment.iteratons" in msg, msg
        assert "did you mean experiment.iterations?" in msg, msg
        assert "gain" not in msg  # a known key is not named
    finally:
        node.destroy_node()
    # the other node of the same file: its own section only (the typo node's keys never reach it)
    node = rclpy.create_node("review_other", context=ros_context, cli_args=cli)
    try:
        with pytest.raises(ParameterError, match=r"/review_other: unknown parameter\(s\) only.for.the.other"):
            declare_params(node, PSET)
    finally:
        node.destroy_node()
    node = rclpy.create_node("review_other", context=ros_context, cli_args=cli)
    try:  # the same key, declared by the node itself after declare_params: named in ``later``
        assert declare_params(node, PSET, later=["only.for.the.other"]) == PSET.defaults()
        assert node.get_parameter("use_sim_time").value is True  # /** reaches every node
    finally:
        node.destroy_node()
    f.write_text(
        "/**:\n  ros__parameters:\n    use_sim_time: true\n    start_type_description_service: false\n"
        "review_ok:\n  ros__parameters:\n    gain: 0.5\n"
        "review_typo:\n  ros__parameters:\n    experiment.iteratons: 3\n"
    )
    node = rclpy.create_node("review_ok", context=ros_context, cli_args=cli)
    try:  # a node sharing the YAML with the typo'd node is not concerned by its section
        assert declare_params(node, PSET)["gain"] == 0.5
    finally:
        node.destroy_node()
    node = rclpy.create_node(
        "review_override",
        context=ros_context,
        parameter_overrides=[Parameter("gian", value=0.5)],
    )
    try:  # parameter_overrides (ltdm up's way) are checked as well
        with pytest.raises(ParameterError, match="gian"):
            declare_params(node, PSET)
    finally:
        node.destroy_node()


# ----------------------------------------------------------------------------- --set values


def test_up_set_reads_values_as_ltdm_run_set_does(tmp_path, capsys):
    """One parser for both ``--set``s: a date-like log name stays text (YAML would read a date,
    which a string parameter refuses), in a list too, and in a params file as rcl reads it."""
    from ltdm_bringup import runner, up

    sets_of = up.paramsets("sim")
    for text in (
        "2024-01-01",
        "2024-01-01 10:00:00",
        "3",
        "0.5",
        "true",
        "[1, 2024-01-01]",
        "",
        "[1",
        "a: b",
    ):
        run = runner.parse_overrides([f"k={text}"])["k"]
        got = up._set_overrides("sim", [f"ltdm_controller:k={text}"], sets_of)[up.CONTROLLER_NODE]["k"]
        assert got == run and type(got) is type(run), (text, got, run)
    assert runner.parse_scalar("2024-01-01") == "2024-01-01" and runner.parse_scalar("[1, 2024-01-01]") == [
        1,
        "2024-01-01",
    ]
    p = up.node_parameters("sim", sets=["ltdm_controller:record.name=2024-01-01"])
    assert p[up.CONTROLLER_NODE]["record.name"] == "2024-01-01"
    assert up.main_up(["sim", "--set", "record.name=2024-01-01", "--print-params"]) == 0
    assert "record.name: '2024-01-01'" in capsys.readouterr().out
    f = tmp_path / "date.yaml"
    f.write_text("ltdm_controller:\n  ros__parameters:\n    record.name: 2024-01-01\n")
    assert up.node_parameters("sim", params_file=f)[up.CONTROLLER_NODE]["record.name"] == "2024-01-01"


# ----------------------------------------------------------------------------- params files


@pytest.mark.ros
def test_up_reads_a_params_file_with_wildcard_sections_as_rclpy_does(ros_context, tmp_path):
    """``/**``, ``/*``, ``/**/<node>``, ``/<node>`` and ``<node>`` sections, in file order (a later
    section over an earlier one): ``ltdm up`` gives each node what rclpy gives it."""
    import rclpy

    from ltdm_bringup import BringupError, up

    f = tmp_path / "wild.yaml"
    f.write_text(
        "/**:\n  ros__parameters:\n    use_sim_time: true\n    seed: 1\n"
        "ltdm_controller:\n  ros__parameters:\n    experiment:\n      iterations: 2\n    pid.kp: 1.0\n"
        "/*:\n  ros__parameters:\n    seed: 2\n"
        "/ltdm_sim:\n  ros__parameters:\n    seed: 3\n    substeps: 2\n"
        "/**/ltdm_controller:\n  ros__parameters:\n    pid.kp: 2.0\n"
    )
    got = up.load_params_file(f, [up.SIM_NODE, up.CONTROLLER_NODE])
    for name in (up.SIM_NODE, up.CONTROLLER_NODE):
        node = rclpy.create_node(name, context=ros_context, cli_args=["--ros-args", "--params-file", str(f)])
        try:
            rcl = {k: p.value for k, p in node._parameter_overrides.items()}
        finally:
            node.destroy_node()
        assert got[name] == rcl, (name, got[name], rcl)
    assert got[up.SIM_NODE] == {"use_sim_time": True, "seed": 3, "substeps": 2}
    assert got[up.CONTROLLER_NODE] == {
        "use_sim_time": True, "seed": 2, "experiment.iterations": 2, "pid.kp": 2.0
    }  # fmt: skip
    # the usual wildcard section: use_sim_time for every node, then the nodes' own
    f.write_text(
        "/**:\n  ros__parameters:\n    use_sim_time: true\n"
        "ltdm_controller:\n  ros__parameters:\n    experiment.iterations: 2\n"
    )
    p = up.node_parameters("sim", params_file=f)
    assert p[up.SIM_NODE]["use_sim_time"] is True and p[up.CONTROLLER_NODE]["use_sim_time"] is True
    assert p[up.CONTROLLER_NODE]["experiment.iterations"] == 2
    assert up.main_up(["sim", "--params-file", str(f), "--print-params"]) == 0
    # a key of one node in the wildcard section reaches the other node too, which refuses it
    f.write_text("/**:\n  ros__parameters:\n    experiment.iterations: 2\n")
    with pytest.raises(BringupError, match="ltdm_sim: unknown parameter 'experiment.iterations'"):
        up.node_parameters("sim", params_file=f)
    for section, reason in (
        ("/ns/ltdm_controller", "for nodes in namespace /ns; ltdm up starts its nodes in the root"),
        ("/ns/*", "for nodes in namespace /ns"),
        ("ltdm_driver", "for no node of these \\(ltdm_sim, ltdm_controller\\)"),
        ("/**/other", "for no node of these"),
    ):
        f.write_text(f"{section}:\n  ros__parameters:\n    seed: 1\n")
        with pytest.raises(BringupError, match=f"section '{re.escape(section)}' is {reason}"):
            up.node_parameters("sim", params_file=f)


# ----------------------------------------------------------------------------- direct_driver


def test_direct_driver_is_the_compositions_not_a_parameter(tmp_path, capsys):
    """``--set direct_driver=true`` in sim (no driver to attach) idled forever; from --set or a
    params file it is refused in both modes, with the reason (Composition sets it on the arm)."""
    from ltdm_bringup import BringupError, up

    for mode in up.MODES:
        for sets in (["direct_driver=true", "ee_source=model"], ["ltdm_controller:direct_driver=false"]):
            with pytest.raises(
                BringupError, match="ltdm_controller: direct_driver is not set by a parameter"
            ):
                up.node_parameters(mode, {}, sets)
    f = tmp_path / "p.yaml"
    f.write_text("ltdm_controller:\n  ros__parameters:\n    direct_driver: true\n    ee_source: model\n")
    with pytest.raises(BringupError, match="direct_driver"):
        up.node_parameters("sim", params_file=f)
    assert up.main_up(["sim", "--set", "direct_driver=true", "--set", "ee_source=model"]) == 2
    assert "puts the controller in the driver's cycle itself" in capsys.readouterr().err
    assert "direct_driver" not in up.node_parameters("arm")[up.CONTROLLER_NODE]  # Composition's to set


# ----------------------------------------------------------------------------- --print-params


@pytest.mark.ros
@pytest.mark.parametrize(
    "mode, node, sets, reason",
    [
        ("arm", "ltdm_driver", {"publish_every": 100}, "not within the command time-out"),
        ("arm", "ltdm_driver", {"late_after_s": 0.0005}, "every feedback would count as late"),
        ("sim", "ltdm_sim", {"period": 0.004, "substeps": 1}, "too long for the arm's joint stops"),
        ("sim", "ltdm_controller", {"experiment.return_mode": "reset"}, "the node cannot reset"),
    ],
)
def test_print_params_refuses_what_the_node_would_refuse(ros_context, capsys, mode, node, sets, reason):
    """Values each valid alone but not together: ``--print-params`` printed them (rc 0) and the
    node refused them when built. Now node_parameters gives the node's own reason."""
    from rclpy.parameter import Parameter

    from ltdm_bringup import BringupError, up

    argv = [x for k, v in sets.items() for x in ("--set", f"{node}:{k}={v}")]
    assert up.main_up([mode, *argv, "--print-params"]) == 2
    assert f"ltdm: error: {node}: " in capsys.readouterr().err
    with pytest.raises(BringupError, match=reason):
        up.node_parameters(mode, {}, [f"{node}:{k}={v}" for k, v in sets.items()])
    # the node itself refuses the same values, for the same reason
    overrides = [Parameter(k, value=v) for k, v in sets.items()]
    if node == "ltdm_driver":
        from ltdm_driver.driver_node import DriverNode as make
    elif node == "ltdm_sim":
        from ltdm_sim.sim_node import make_node as make
    else:
        from ltdm_control.controller_node import make_node as make
    with pytest.raises(Exception, match=reason):
        make(context=ros_context, parameter_overrides=overrides)


@pytest.mark.ros
def test_a_run_time_value_is_coerced_as_a_parameter_file_value_is(ros_context):
    """`ros2 param set /ltdm_controller ddilc.kp 200` (an integer for a double) was refused with
    rclpy's "Wrong parameter type" though the same value in a parameter file, or `ltdm run
    --set`, is taken; a value out of range is still refused (in rclpy's words, before ours)."""
    from ltdm_control.controller_node import make_node
    from rclpy.parameter import Parameter

    node = make_node(context=ros_context)
    try:
        (r,) = node.set_parameters([Parameter("ddilc.kp", value=200)])
        assert r.successful, r.reason
        assert node.get_parameter("ddilc.kp").value == 200.0
        assert node.get_parameter("ddilc.kp").type_ is Parameter.Type.DOUBLE
        assert node.core.values["ddilc.kp"] == 200.0
        (r,) = node.set_parameters([Parameter("ddilc.kp", value="fast")])
        assert not r.successful and node.get_parameter("ddilc.kp").value == 200.0
        (r,) = node.set_parameters([Parameter("ddilc.beta", value=1.0)])  # its range ends at 0
        assert not r.successful and "ddilc.beta" in r.reason
        # an integer out of range is refused for its range, not its type (a params review)
        for name, value in (("ddilc.kp", 100000), ("measurement_timeout", 0)):
            (r,) = node.set_parameters([Parameter(name, value=value)])
            assert not r.successful and "range" in r.reason and "type" not in r.reason.lower(), r.reason
        assert node.get_parameter("ddilc.kp").value == 200.0
    finally:
        node.destroy_node()


def test_a_log_folder_that_cannot_be_used_is_refused_before_any_node_starts(tmp_path, capsys):
    """A file where the logs' folder should be passed --print-params, and the start then took
    both nodes down with a traceback (FileExistsError in the controller's service callback)."""
    from ltdm_bringup import BringupError, up

    f = tmp_path / "a_file"
    f.write_text("not a folder")
    assert up.main_up(["sim", f"log_dir:={f}", "--print-params"]) == 2
    err = capsys.readouterr().err
    assert f"ltdm: error: ltdm_controller: record.dir {f}: not a folder (a file is there)" in err
    with pytest.raises(BringupError, match="cannot be created"):
        up.node_parameters("sim", {"log_dir": str(f / "logs")})
    assert up.node_parameters("sim", {"log_dir": str(tmp_path / "new" / "logs")})  # created at start


# ----------------------------------------------------------------------------- hub_address


def test_hub_address_is_ipv4_or_a_host_name_and_for_the_arm_only(capsys):
    """``::1`` was split at its last colon into host '::' and port 1; in sim the argument was
    silently dropped."""
    from ltdm_bringup import BringupError, up

    for text, host, port in (
        ("10.1.2.3:5000", "10.1.2.3", 5000),
        ("127.0.0.1", "127.0.0.1", None),
        ("hub.local:47100", "hub.local", 47100),
        ("ethercat-hub", "ethercat-hub", None),
    ):
        assert up.parse_hub_address(text) == (host, port)
        driver = up.launch_overrides("arm", {"hub_address": text})[up.DRIVER_NODE]
        assert driver["hub_host"] == host and driver.get("hub_port") == port
    for text, reason in (
        ("::1", "IPv6 address\\? the hub speaks IPv4 only"),
        ("[::1]:47100", "IPv6"),
        ("fe80::1:47100", "IPv6"),
        ("300.1.1.1", "'300.1.1.1' is not an IPv4 address"),
        (":47100", "'' is not a host name"),
        ("bad host:1", "'bad host' is not a host name"),
        ("h:x", "port 'x' is not a number"),
        ("h:0", "port 0 is not in \\[1, 65535\\]"),
        ("h:70000", "port 70000 is not in"),
    ):
        with pytest.raises(BringupError, match=reason):
            up.node_parameters("arm", {"hub_address": text})
    with pytest.raises(BringupError, match="the sim has no hub; hub_address is for the arm"):
        up.node_parameters("sim", {"hub_address": "10.1.2.3"})
    assert up.main_up(["sim", "hub_address:=10.1.2.3", "--print-params"]) == 2
    assert "the sim has no hub" in capsys.readouterr().err
    assert up.node_parameters("sim", {"hub_address": ""})  # empty: not given (the launch default)


# ----------------------------------------------------------------------------- executor


@pytest.mark.ros
def test_an_executor_that_cannot_be_built_still_destroys_the_nodes(ros_context, monkeypatch, capsys):
    """The executor was built outside the guard that destroys the nodes on failure (on the arm
    the driver's destroy, its last pretension, would not run); --threads below 1 is refused."""
    import rclpy.executors
    import rclpy.node

    from ltdm_bringup import BringupError, up

    destroyed = []
    real = rclpy.node.Node.destroy_node

    def spy(self):
        destroyed.append(self.get_name())
        return real(self)

    def boom(*args, **kwargs):
        raise RuntimeError("no executor today")

    monkeypatch.setattr(rclpy.node.Node, "destroy_node", spy)
    monkeypatch.setattr(rclpy.executors, "SingleThreadedExecutor", boom)
    params = up.node_parameters("sim", {"iterations": "1"}, ["trajectory.duration=1.0"])
    with pytest.raises(RuntimeError, match="no executor today"):
        up.Composition("sim", params, context=ros_context, executor="single")
    assert sorted(destroyed) == sorted([up.SIM_NODE, up.CONTROLLER_NODE])
    destroyed.clear()
    for threads in (-1, 0):  # refused before any node is built
        with pytest.raises(BringupError, match=f"threads={threads}: the multi-threaded executor needs"):
            up.Composition("sim", params, context=ros_context, executor="multi", threads=threads)
    with pytest.raises(BringupError, match="unknown executor 'fast'"):
        up.Composition("sim", params, context=ros_context, executor="fast")
    assert destroyed == []
    for bad in ("-1", "0", "two"):
        assert up.main_up(["sim", "--executor", "multi", "--threads", bad]) == 2
        assert f"argument --threads: expected an integer >= 1, got '{bad}'" in capsys.readouterr().err


# ----------------------------------------------------------------------------- exit status


@pytest.mark.ros
def test_until_done_interrupted_by_a_signal_exits_130_or_143(monkeypatch, capsys):
    """``--until-done`` ended by SIGINT or SIGTERM before the experiment was done exited 0, as if
    it were done. Real signals, through ltdm up's handlers, as the spinning starts."""
    import gc
    import signal

    from ltdm_bringup import up

    real_spin = up.Composition.spin
    sent = []

    def spin(self, **kwargs):
        for sig in sent:
            signal.raise_signal(sig)  # the handler runs at once, in this (the main) thread
        return real_spin(self, **kwargs)

    monkeypatch.setattr(up.Composition, "spin", spin)
    argv = ["sim", "iterations:=1", "controller:=pid", "--keep-ros-env", "--executor", "single"]
    argv += ["--set", "record.enabled=false", "--set", "trajectory.duration=1.0"]
    try:
        idle = ["--set", "ltdm_controller:autostart=false"]
        for signals, until_done, status, said, extra in (
            ([signal.SIGINT], True, 130, "interrupted by SIGINT before the experiment was done", []),
            ([signal.SIGTERM], True, 143, "interrupted by SIGTERM before the experiment was done", []),
            ([signal.SIGINT, signal.SIGINT], True, 130, "", []),  # the second Ctrl-C interrupts at once
            ([signal.SIGTERM], False, 0, "", []),  # without --until-done a signal is the normal end
            ([signal.SIGINT], False, 0, "ltdm up: interrupted (idle: no experiment was started)", idle),
        ):
            sent[:] = signals
            assert up.main_up([*argv, *extra, *(["--until-done"] if until_done else [])]) == status, signals
            assert said in capsys.readouterr().err
    finally:
        gc.unfreeze()  # main_up froze the test session's heap
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the handlers are back


# ----------------------------------------------------------------------------- dependencies

#: ROS packages (package.xml only: a ROS installation, or the dev venv's wheels, provides them).
ROS_PACKAGES = {
    "rclpy", "rcl_interfaces", "builtin_interfaces", "std_msgs", "std_srvs", "sensor_msgs",
    "geometry_msgs", "diagnostic_msgs", "rosgraph_msgs", "lifecycle_msgs", "launch", "launch_ros",
    "ament_index_python",
}  # fmt: skip
#: Python imports -> (pip distribution for install_requires, rosdep key for package.xml or None:
#: pip only, README's `pip install` line).
PYTHON_DEPS = {
    "numpy": ("numpy", "python3-numpy"),
    "yaml": ("pyyaml", "python3-yaml"),
    "scipy": ("scipy", "python3-scipy"),
    "matplotlib": ("matplotlib", "python3-matplotlib"),
    "numba": ("numba", "python3-numba"),
    "llvmlite": ("numba", "python3-numba"),  # numba's own, at the version numba pins
    "mujoco": ("mujoco", "python3-mujoco-pip"),  # rosdep's pip keys (a packaging review)
    "mcap": ("mcap", None),
    "mcap_ros2": ("mcap-ros2-support", None),
    "rosbags": ("rosbags", "python3-rosbags-pip"),
    "lz4": ("lz4", None),
    "zstandard": ("zstandard", None),
}
PACKAGES = ("ltdm_msgs_py", "ltdm_sim", "ltdm_driver", "ltdm_control", "ltdm_bringup")


def _imports(pkg_dir):
    import ast
    import sys

    found = {}
    files = [*(pkg_dir / pkg_dir.name).rglob("*.py"), *(pkg_dir / "launch").glob("*.py")]
    for f in files:
        for n in ast.walk(ast.parse(f.read_text())):
            if isinstance(n, ast.Import):
                names = [a.name.split(".")[0] for a in n.names]
            elif isinstance(n, ast.ImportFrom) and n.level == 0 and n.module:
                names = [n.module.split(".")[0]]
            else:
                continue
            for m in names:
                if m not in sys.stdlib_module_names and m != pkg_dir.name:
                    found.setdefault(m, f.name)
    return found


def _declared(pkg_dir):
    import ast
    import re
    import xml.etree.ElementTree as ET

    xml = {e.text for e in ET.parse(pkg_dir / "package.xml").getroot() if e.tag in ("exec_depend", "depend")}
    setup = ast.parse((pkg_dir / "setup.py").read_text())
    (req,) = [k.value for n in ast.walk(setup) if isinstance(n, ast.Call) for k in n.keywords
              if k.arg == "install_requires"]  # fmt: skip
    pip = {re.split(r"[<>=!~ \[]", ast.literal_eval(r))[0].lower() for r in req.elts}
    return xml, pip


def test_requirements_ros_holds_what_rosdep_does_not_and_the_docs_install_it():
    """On a ROS installation rosdep gives the ROS packages and the python3-* keys; the rest
    comes from requirements-ros.txt (which the dev environment includes, so it is one list).
    docs/ros.md once said requirements-dev.txt, whose ROS wheels would shadow the installation."""
    import importlib.metadata
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]

    def names(path):
        lines = (ln.split("#")[0].strip() for ln in path.read_text().splitlines())
        return {re.split(r"[<>=!~ \[]", ln)[0].lower() for ln in lines if ln and not ln.startswith("-")}

    ros_req = names(root / "requirements-ros.txt")
    pip_only = {dist for dist, key in PYTHON_DEPS.values() if key is None}
    pulled = {r.split(";")[0].split("<")[0].split(">")[0].split("=")[0].strip().lower()
              for d in ros_req for r in importlib.metadata.requires(d) or ()}  # fmt: skip
    assert pip_only <= ros_req | pulled, pip_only - ros_req - pulled
    # rosdep's keys are left to rosdep, but numba (python3-numba is missing or too old on some
    # platforms: the README's pip line always had it) and rosdep's pip keys (the same pip
    # install, which a PEP 668 system refuses: the README's venv takes requirements-ros.txt)
    apt = {dist for dist, key in PYTHON_DEPS.values() if key is not None and not key.endswith("-pip")}
    assert not ros_req & apt - {"numba"}
    # what the recorder imports itself is listed, not only pulled in by mcap (a packaging review)
    assert {"zstandard", "lz4"} <= ros_req
    assert not any(n.startswith("ros-") for n in ros_req)
    assert "-r requirements-ros.txt" in (root / "requirements-dev.txt").read_text()
    assert not names(root / "requirements-dev.txt") & ros_req  # listed once
    for doc in ("README.md", "docs/ros.md"):
        text = (root / doc).read_text()
        assert (
            "requirements-ros.txt" in text and "pip install -r src/ltdm/requirements-dev.txt" not in text
        ), doc


def test_every_import_of_a_package_is_declared_in_its_package_xml_and_setup_py():
    """ltdm_control imported ltdm_sim and mujoco, ltdm_sim std_srvs, ltdm_bringup yaml, numpy
    and (its launch files) launch, launch_ros, ament_index_python, undeclared; ltdm_driver
    declared lifecycle_msgs, which nothing imports."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    missing = []
    for pkg in PACKAGES:
        xml, pip = _declared(root / pkg)
        assert not pip & ROS_PACKAGES, (pkg, "ROS wheels are not install requirements", pip & ROS_PACKAGES)
        for module, where in sorted(_imports(root / pkg).items()):
            if module in ROS_PACKAGES or module.startswith("ltdm_"):
                if module not in xml:
                    missing.append(f"{pkg}/package.xml: exec_depend {module} ({where})")
                if module.startswith("ltdm_") and module not in pip:
                    missing.append(f"{pkg}/setup.py: install_requires {module} ({where})")
            elif module in PYTHON_DEPS:
                dist, key = PYTHON_DEPS[module]
                if dist not in pip:
                    missing.append(f"{pkg}/setup.py: install_requires {dist} ({where})")
                if key is not None and key not in xml:
                    missing.append(f"{pkg}/package.xml: exec_depend {key} ({where})")
            else:
                missing.append(f"{pkg}: {module} ({where}) is in neither table of this test")
    assert not missing, "\n".join(missing)
    driver_xml, _ = _declared(root / "ltdm_driver")
    assert "lifecycle_msgs" not in driver_xml and "lifecycle_msgs" not in _imports(root / "ltdm_driver")


def test_a_deprecated_sim_alias_that_disagrees_with_its_new_name_is_refused_before_any_node():
    """The sim refuses command_timeout and command_timeout_s given with different values; ltdm up
    and --print-params let it through, and the controller node was up before the sim refused."""
    from ltdm_bringup import BringupError, up

    bad = ["ltdm_sim:command_timeout=0.1", "ltdm_sim:command_timeout_s=0.2"]
    with pytest.raises(
        BringupError, match=r"ltdm_sim: command_timeout \(deprecated\) = 0.1 and command_timeout_s"
    ):
        up.node_parameters("sim", sets=bad)
    alone = up.node_parameters("sim", sets=bad[:1])[up.SIM_NODE]  # the alias alone: the node moves it
    assert alone["command_timeout"] == 0.1
    same = up.node_parameters("sim", sets=["ltdm_sim:command_timeout=0.2", "ltdm_sim:command_timeout_s=0.2"])
    assert same[up.SIM_NODE]["command_timeout_s"] == 0.2


# ----------------------------------------------------------------------------- a params review


def test_print_params_refuses_what_the_nodes_would_refuse(capsys, tmp_path):
    """--print-params printed a DDILC law the controller refuses (phi_c1 >= phi_c2), a posture
    outside the joint ranges and a trajectory file with kind 'sine'; its output, fed to the
    nodes as --params-file (docs/ros.md), then failed there."""
    from ltdm_bringup import up

    posture = "[1.9, 1.9, 1.9, 1.9, 1.9, 1.9, 1.9]"
    for setting, why in (
        ("ltdm_controller:ddilc.phi_c1=0.5", "must be below ddilc.phi_c2"),
        (f"ltdm_sim:initial_posture={posture}", "outside the joint ranges at shoulder_flexion"),
        ("ltdm_controller:trajectory.kind=file", "trajectory.file is empty"),
    ):
        assert up.main_up(["sim", "--set", setting, "--print-params"]) == 2, setting
        assert why in capsys.readouterr().err, setting
    # another controller's ddilc.* is checked when it is switched to, as the node does
    assert up.main_up(["sim", "--set", "ltdm_controller:experiment.controller=pid",
                       "--set", "ltdm_controller:ddilc.phi_c1=0.5", "--print-params"]) == 0  # fmt: skip
    capsys.readouterr()


def test_ltdm_up_passes_rclpys_own_parameters_and_refuses_the_arms_options_in_sim(capsys, tmp_path):
    """A file with start_type_description_service (which every node takes) was refused by
    `ltdm up`; `ltdm up sim --enable --via-topics` started without a word; a mistyped name got
    no suggestion (ltdm run's --set gives one)."""
    import yaml

    from ltdm_bringup import up

    f = tmp_path / "p.yaml"
    f.write_text(
        yaml.safe_dump({"ltdm_controller": {"ros__parameters": {"start_type_description_service": False}}})
    )
    params = up.node_parameters("sim", {}, [], up.config_path("sim"))
    assert "start_type_description_service" not in params["ltdm_controller"]
    assert up.main_up(["sim", "--params-file", str(f), "--print-params"]) == 0
    out = yaml.safe_load(capsys.readouterr().out)
    assert out["ltdm_controller"]["ros__parameters"]["start_type_description_service"] is False
    for opt in ("--enable", "--via-topics"):
        assert up.main_up(["sim", opt, "--print-params"]) == 2
        assert f"ltdm: error: {opt}: for 'ltdm up arm'" in capsys.readouterr().err
    assert up.main_up(["sim", "--set", "ltdm_controller:ddilc.bta=1", "--print-params"]) == 2
    assert "unknown parameter 'ddilc.bta' (did you mean ddilc.beta?)" in capsys.readouterr().err


def test_ltdm_run_names_a_sim_value_the_plant_refuses_as_its_config_does(capsys, tmp_path):
    """A value each spec takes but the plant refuses was said without its sim. prefix
    ("effects.tension_noise_std"), where the spec's own errors say "sim.effects..."; and
    `ltdm params` did not say how many values an array takes."""
    from ltdm_bringup import cli

    assert (
        cli.main(["run", "--set", "sim.effects.tension_noise_std=-0.5", "--out", str(tmp_path / "x.mcap")])
        == 2
    )
    assert "bad parameter: sim.effects.tension_noise_std" in capsys.readouterr().err
    assert cli.main(["params"]) == 0
    assert (
        "initial_posture (double_array [-2.0, 2.0], exactly 7 values (read-only))" in capsys.readouterr().out
    )


def test_a_params_file_reads_as_rcl_reads_it_for_the_nodes(capsys, tmp_path):
    """rcl takes a plain y/n as a bool and refuses a list mixing integers and floats; PyYAML took
    'y' as text and the mixed list as numbers, so `ltdm up` accepted what the node given the same
    file refused (one with a traceback from rclpy.init; a params review)."""
    from ltdm_bringup import BringupError, up

    f = tmp_path / "p.yaml"
    f.write_text("ltdm_controller:\n  ros__parameters:\n    record:\n      name: y\n")
    with pytest.raises(BringupError, match="record.name: expected a string, got True"):
        up.node_parameters("sim", {}, [], f)
    f.write_text(
        "ltdm_sim:\n  ros__parameters:\n    initial_posture: [0, 0.55, 0.55, 0.785, 0.785, 0.0, 0.0]\n"
    )
    with pytest.raises(BringupError, match="initial_posture: .* mixes integers and floats"):
        up.node_parameters("sim", {}, [], f)
    f.write_text("ltdm_controller:\n  ros__parameters:\n    record:\n      name: 'y'\n")  # quoted: text
    assert up.node_parameters("sim", {}, [], f)["ltdm_controller"]["record.name"] == "y"


def test_a_removed_sim_parameter_is_refused_with_its_reason_on_every_path(ros_context, capsys, tmp_path):
    """effects.friction_v0 went with the smooth friction law (twentieth session); an old config
    giving it was offered "did you mean effects.friction_mu_phi?", the friction's strength."""
    from ltdm_msgs_py.errors import ParameterError
    from ltdm_sim.sim_node import SIM_PARAMS, make_node
    from rclpy.parameter import Parameter

    from ltdm_bringup import cli, up

    why = "effects.friction_v0 is no more: the sheath friction is MuJoCo's tendon friction loss"
    with pytest.raises(ParameterError, match=why):
        SIM_PARAMS.validate({"effects.friction_v0": 0.002}, partial=True)
    assert cli.main(["run", "--set", "sim.effects.friction_v0=0.002", "--out", str(tmp_path / "x.mcap")]) == 2
    err = capsys.readouterr().err
    assert "bad parameter: sim.effects.friction_v0 is no more" in err and "did you mean" not in err
    with pytest.raises(ParameterError, match=why):
        make_node(context=ros_context, parameter_overrides=[Parameter("effects.friction_v0", value=0.002)])
    assert up.main_up(["sim", "--set", "ltdm_sim:effects.friction_v0=0.002", "--print-params"]) == 2
    assert why in capsys.readouterr().err
