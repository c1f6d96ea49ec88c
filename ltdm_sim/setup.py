"""ament_python package ltdm_sim; also pip-installable without ROS."""

from setuptools import find_packages, setup

package_name = "ltdm_sim"


setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    package_data={package_name: ["models/*.xml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["numpy>=1.24", "mujoco>=3.1", "ltdm_msgs_py"],
    zip_safe=True,
    maintainer="LTDM-Arm maintainers",
    maintainer_email="ltdm-arm@example.org",
    description=(
        "MuJoCo simulation of the LTDM-Arm behind the same interface as the hardware driver, a UDP hub emulator and the sim node."  # noqa: E501
    ),
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "sim_node = ltdm_sim.sim_node:main",
            "hub_emulator = ltdm_sim.hub_emulator:main",
        ],
    },
)
