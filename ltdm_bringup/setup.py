"""ament_python package ltdm_bringup; also pip-installable without ROS."""

import os

from setuptools import find_packages, setup

package_name = "ltdm_bringup"
here = os.path.dirname(os.path.abspath(__file__))


def _tree(folder, dest=None):
    """data_files entries installing ``folder`` (recursively) under share/<pkg>/``dest``."""
    entries = []
    for root, _dirs, files in os.walk(os.path.join(here, folder)):
        rel = os.path.relpath(root, here)
        dest_rel = os.path.join(dest or folder, os.path.relpath(root, os.path.join(here, folder)))
        paths = [os.path.join(rel, f) for f in files if not f.endswith(".pyc")]
        if paths:
            entries.append((os.path.normpath(os.path.join("share", package_name, dest_rel)), paths))
    return entries


setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    package_data={package_name: ["config/*.yaml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        *_tree("launch"),
        *_tree("ltdm_bringup/config", "config"),
    ],
    install_requires=["pyyaml>=6", "numpy>=1.24", "ltdm_msgs_py", "ltdm_sim", "ltdm_driver", "ltdm_control"],
    zip_safe=True,
    maintainer="LTDM-Arm maintainers",
    maintainer_email="ltdm-arm@example.org",
    description=(
        "Launch files, parameter files and the `ltdm` command that runs whole LTDM-Arm experiments."  # noqa: E501
    ),
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "ltdm = ltdm_bringup.cli:main",
        ],
    },
)
