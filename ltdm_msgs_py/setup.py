"""ament_python package ltdm_msgs_py; also pip-installable without ROS."""

from setuptools import find_packages, setup

package_name = "ltdm_msgs_py"


setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["numpy>=1.24", "rosbags>=0.10"],
    zip_safe=True,
    maintainer="LTDM-Arm maintainers",
    maintainer_email="ltdm-arm@example.org",
    description=(
        "Shared interfaces of the LTDM-Arm suite: arm constants, topics and QoS, message conversions, the UDP wire format of the EtherCAT hub, parameter specs."  # noqa: E501
    ),
    license="Apache-2.0",
    entry_points={
        "console_scripts": [],
    },
)
