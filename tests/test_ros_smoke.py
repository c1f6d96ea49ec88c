"""The test environment runs real ROS 2: two nodes exchange a JointState over DDS."""

import pytest
from conftest import spin_until

pytestmark = pytest.mark.ros


def test_two_nodes_exchange_joint_state_over_dds(ros_context):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState

    pub_node = rclpy.create_node("smoke_pub", context=ros_context)
    sub_node = rclpy.create_node("smoke_sub", context=ros_context)
    got = []
    pub = pub_node.create_publisher(JointState, "/ltdm_test/smoke", 10)
    sub_node.create_subscription(JointState, "/ltdm_test/smoke", got.append, 10)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(pub_node)
    ex.add_node(sub_node)
    msg = JointState(name=["a", "b"], position=[0.25, -1.5])

    def received():
        if not got:
            pub.publish(msg)
        return bool(got)

    assert spin_until(ex, received, timeout=30.0), "no JointState arrived over DDS"
    assert list(got[0].name) == ["a", "b"]
    assert list(got[0].position) == [0.25, -1.5]
    # Real DDS, not an intra-process shortcut: the subscription saw a remote publisher.
    assert sub_node.count_publishers("/ltdm_test/smoke") == 1
    ex.shutdown()
    pub_node.destroy_node()
    sub_node.destroy_node()
