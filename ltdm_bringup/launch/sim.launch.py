"""Simulated LTDM-Arm experiment: sim node (lock-step) + controller node, recording.

    ros2 launch ltdm_bringup sim.launch.py controller:=ddilc iterations:=10 payload:=0.25 log_dir:=logs

Parameters come from ``config/sim.yaml``; the launch arguments override them
through ``ltdm_bringup.up.launch_overrides`` -- the same mapping ``ltdm up
sim`` uses on a machine without ``launch``, so both start the same nodes
with the same parameters. An empty argument keeps the YAML value.

``processes:=one`` (the default) runs both nodes in one process, exactly ``ltdm up sim`` (the
lock-step loop about twice as fast as across processes, docs/performance.md);
``processes:=two`` starts ``sim_node`` and ``controller_node`` as separate processes; when
one of them exits (a refused parameter, a crash, Ctrl-C) the launch shuts the other down.
"""

import os

from ament_index_python.packages import get_package_prefix, get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, ExecuteProcess, OpaqueFunction, Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

MODE = "sim"


def _nodes(context):
    from ltdm_bringup import up

    args = {a.name: LaunchConfiguration(a.name).perform(context) for a in up.LAUNCH_ARGS}
    config = os.path.join(get_package_share_directory("ltdm_bringup"), "config", f"{MODE}.yaml")
    if up.one_process(LaunchConfiguration(up.PROCESSES_ARG.name).perform(context)):
        # ltdm up's composition, on the same YAML and arguments (one rclpy process)
        ltdm = os.path.join(get_package_prefix("ltdm_bringup"), "lib", "ltdm_bringup", "ltdm")
        cmd = up.launch_command(MODE, args, config, executable=ltdm)
        return [ExecuteProcess(cmd=cmd, name="ltdm_up_sim", output="screen")]
    over = up.launch_overrides(MODE, args)
    # the controller at the hardware node's period, from the same YAML and arguments (as ltdm up)
    period = up.node_parameters(MODE, args, params_file=config)[up.CONTROLLER_NODE]["control_period"]
    over[up.CONTROLLER_NODE]["control_period"] = period
    return [
        Node(
            package="ltdm_sim",
            executable="sim_node",
            name=up.SIM_NODE,
            parameters=[config, over[up.SIM_NODE]],
            output="screen",
            on_exit=Shutdown(reason=f"{up.SIM_NODE} exited"),  # not the other node alone, forever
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
                default_value="true",
                description="controller on /clock (the lock-step sim's time) instead of the wall clock",
            ),
            DeclareLaunchArgument(
                "processes",
                default_value="one",
                description="one: sim and controller in one process (ltdm up); "
                "two: separate processes over DDS",
            ),
            OpaqueFunction(function=_nodes),
        ]
    )
