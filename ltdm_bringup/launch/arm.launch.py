"""LTDM-Arm hardware experiment: driver node (UDP to the EtherCAT hub) + controller node.

    ros2 launch ltdm_bringup arm.launch.py hub_address:=192.168.10.2:47100 controller:=ddilc log_dir:=logs

Parameters come from ``config/arm.yaml``; the launch arguments override them
through ``ltdm_bringup.up.launch_overrides`` -- the same mapping ``ltdm up
arm`` uses without ``launch``. The driver starts disabled: enable it with
``ros2 service call /ltdm/enable std_srvs/srv/SetBool "{data: true}"``, then
start the experiment with ``ros2 service call /ltdm/experiment/start std_srvs/srv/Trigger``.

``processes:=one`` (the default) runs both nodes in one process, exactly ``ltdm up arm``: the
controller is called in the driver's cycle, no DDS between measurement and command (the ROS 2
counterpart of a ros2_control read-update-write). ``processes:=two`` starts ``driver_node`` and
``controller_node`` as separate processes over the topics; on a loaded machine that loop
misses its periods and does not hold the arm (docs/ros.md, "Real time: the arm path"); when
one of them exits the launch shuts the other down.
"""

import os

from ament_index_python.packages import get_package_prefix, get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, ExecuteProcess, OpaqueFunction, Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

MODE = "arm"


def _nodes(context):
    from ltdm_bringup import up

    args = {a.name: LaunchConfiguration(a.name).perform(context) for a in up.LAUNCH_ARGS}
    config = os.path.join(get_package_share_directory("ltdm_bringup"), "config", f"{MODE}.yaml")
    if up.one_process(LaunchConfiguration(up.PROCESSES_ARG.name).perform(context)):
        # ltdm up's composition, on the same YAML and arguments (one rclpy process)
        ltdm = os.path.join(get_package_prefix("ltdm_bringup"), "lib", "ltdm_bringup", "ltdm")
        cmd = up.launch_command(MODE, args, config, executable=ltdm)
        return [ExecuteProcess(cmd=cmd, name="ltdm_up_arm", output="screen")]
    over = up.launch_overrides(MODE, args)
    # the controller at the hardware node's period, from the same YAML and arguments (as ltdm up)
    period = up.node_parameters(MODE, args, params_file=config)[up.CONTROLLER_NODE]["control_period"]
    over[up.CONTROLLER_NODE]["control_period"] = period
    return [
        Node(
            package="ltdm_driver",
            executable="driver_node",
            name=up.DRIVER_NODE,
            parameters=[config, over[up.DRIVER_NODE]],
            output="screen",
            on_exit=Shutdown(reason=f"{up.DRIVER_NODE} exited"),  # not the other node alone, forever
        ),
        Node(
            package="ltdm_control",
            executable="controller_node",
            name=up.CONTROLLER_NODE,
            parameters=[config, over[up.CONTROLLER_NODE]],
            output="screen",
            on_exit=Shutdown(reason=f"{up.CONTROLLER_NODE} exited"),
        ),
    ]


def generate_launch_description():
    return LaunchDescription(
        [
            DeclareLaunchArgument("controller", default_value="", description="ddilc, cmc, pid or pilc"),
            DeclareLaunchArgument("iterations", default_value="", description="number of trials"),
            DeclareLaunchArgument(
                "payload",
                default_value="",
                description="mass at the hand (kg): the sim's payload; on the arm written to the log "
                "metadata only",
            ),
            DeclareLaunchArgument(
                "hub_address",
                default_value="",
                description="EtherCAT hub as host[:port], IPv4 or a host name (arm only: refused in sim)",
            ),
            DeclareLaunchArgument(
                "log_dir", default_value="", description="record the trials to MCAP logs in this folder"
            ),
            DeclareLaunchArgument(
                "use_sim_time",
                default_value="false",
                description="controller on /clock (the lock-step sim's time) instead of the wall clock",
            ),
            DeclareLaunchArgument(
                "processes",
                default_value="one",
                description="one: driver and controller in one process, the controller in the "
                "driver's cycle; two: separate processes over DDS (does not hold the arm on a "
                "loaded machine)",
            ),
            OpaqueFunction(function=_nodes),
        ]
    )
