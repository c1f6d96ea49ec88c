"""ament_python package ltdm_control; also pip-installable without ROS."""

from setuptools import find_packages, setup

package_name = "ltdm_control"


setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    package_data={package_name: ["config/*.yaml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=[
        "numpy>=1.24",
        "numba>=0.60",
        "scipy>=1.10",
        "pyyaml>=6",
        "matplotlib>=3.7",
        "mcap>=1.1",
        "mcap-ros2-support>=0.5",
        "rosbags>=0.10",
        "mujoco>=3.1",
        "lz4",
        "zstandard",
        "ltdm_msgs_py",
        "ltdm_sim",
    ],
    zip_safe=True,
    maintainer="LTDM-Arm maintainers",
    maintainer_email="ltdm-arm@example.org",
    description=(
        "Hill-type muscle model, kinematics, DDILC and baseline controllers, MCAP recording, replay analysis and the controller node of the LTDM-Arm suite."  # noqa: E501
    ),
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "controller_node = ltdm_control.controller_node:main",
        ],
    },
)
