"""ament_python package ltdm_driver; also pip-installable without ROS."""

from setuptools import find_packages, setup

package_name = "ltdm_driver"


setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["numpy>=1.24", "ltdm_msgs_py"],
    zip_safe=True,
    maintainer="LTDM-Arm maintainers",
    maintainer_email="ltdm-arm@example.org",
    description=(
        "UDP bridge from ROS 2 to the LTDM-Arm's EtherCAT hub, with safety states, watchdogs and diagnostics."  # noqa: E501
    ),
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "driver_node = ltdm_driver.driver_node:main",
        ],
    },
)
