"""The packages build the ROS way: `colcon build` of the repository in a workspace's src/.

colcon (from PyPI, in the dev environment) identifies the five ament_python
packages by their package.xml and installs them as on a ROS 2 machine:
executables in lib/<package>/ (where `ros2 run` looks), the ament index
marker, package.xml, launch and config files in share/<package>/.
"""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("ltdm_msgs_py", "ltdm_sim", "ltdm_driver", "ltdm_control", "ltdm_bringup")
EXECUTABLES = {
    "ltdm_sim": ("sim_node", "hub_emulator"),
    "ltdm_driver": ("driver_node",),
    "ltdm_control": ("controller_node",),
    "ltdm_bringup": ("ltdm",),
}


@pytest.mark.slow
def test_colcon_build_installs_every_package_the_ros_way(tmp_path):
    colcon = shutil.which("colcon") or str(Path(sys.executable).with_name("colcon"))
    if not Path(colcon).exists():
        pytest.skip("colcon is not installed in this environment")
    src = tmp_path / "src"
    src.mkdir()
    (src / "ltdm").symlink_to(ROOT)
    env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1")
    r = subprocess.run(
        [colcon, "--log-base", str(tmp_path / "log"), "build", "--base-paths", str(src),
         "--build-base", str(tmp_path / "build"), "--install-base", str(tmp_path / "install")],
        cwd=tmp_path, capture_output=True, text=True, timeout=600, env=env,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert f"Summary: {len(PACKAGES)} packages finished" in r.stdout
    inst = tmp_path / "install"
    for pkg in PACKAGES:
        share = inst / pkg / "share"
        assert (share / "ament_index" / "resource_index" / "packages" / pkg).exists(), pkg
        assert (share / pkg / "package.xml").exists(), pkg
        for exe in EXECUTABLES.get(pkg, ()):
            assert (inst / pkg / "lib" / pkg / exe).exists(), f"{pkg}/{exe}: ros2 run would not find it"
    share = inst / "ltdm_bringup" / "share" / "ltdm_bringup"
    assert (share / "launch" / "sim.launch.py").exists() and (share / "launch" / "arm.launch.py").exists()
    assert (share / "config" / "sim.yaml").exists() and (share / "config" / "arm.yaml").exists()
    # The installed command runs from the install space.
    site = sorted(inst.glob("*/lib/python3*/site-packages"))
    env["PYTHONPATH"] = os.pathsep.join(str(p) for p in site)
    out = subprocess.run(
        [sys.executable, str(inst / "ltdm_bringup" / "lib" / "ltdm_bringup" / "ltdm"), "params"],
        capture_output=True, text=True, timeout=120, env=env, cwd=tmp_path,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "experiment.controller" in out.stdout
    # what arm.launch.py runs by default (processes:=one), from the install space
    from ltdm_bringup import up

    ltdm = inst / "ltdm_bringup" / "lib" / "ltdm_bringup" / "ltdm"
    cmd = up.launch_command(
        "arm", {"hub_address": "10.0.0.2:47100"}, share / "config" / "arm.yaml", executable=ltdm
    )
    out = subprocess.run(
        [sys.executable, *cmd, "--print-params"],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
        cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr
    assert "hub_host: 10.0.0.2" in out.stdout
    # The installed sim node starts from the install space alone (its model, its parameters)
    # and stops cleanly on Ctrl-C (a packaging review: only files and --print-params were checked).
    import signal
    import threading

    from conftest import assert_clean_exit, kill_leftovers

    proc = subprocess.Popen(
        [sys.executable, str(inst / "ltdm_sim" / "lib" / "ltdm_sim" / "sim_node")],
        stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=env, cwd=tmp_path,
    )  # fmt: skip
    lines, up_said = [], threading.Event()

    def read():
        for line in proc.stderr:
            lines.append(line)
            if "LTDM-Arm sim up" in line:
                up_said.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        assert up_said.wait(120), "".join(lines)[-3000:]
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)
        reader.join(10)
    finally:
        kill_leftovers(proc)
    assert_clean_exit(proc, "".join(lines))
    where = subprocess.run(
        [sys.executable, "-c", "import ltdm_sim.model as m; print(m.__file__)"],
        capture_output=True, text=True, timeout=60, env=env, cwd=tmp_path,
    ).stdout  # fmt: skip
    assert where.startswith(str(inst)), where  # the installed package ran, not the checkout's
