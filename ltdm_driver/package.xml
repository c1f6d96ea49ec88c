<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>ltdm_driver</name>
  <version>0.1.0</version>
  <description>UDP bridge from ROS 2 to the LTDM-Arm's EtherCAT hub, with safety states, watchdogs and diagnostics.</description>
  <maintainer email="ltdm-arm@example.org">LTDM-Arm maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>ltdm_msgs_py</exec_depend>
  <!-- 7.1.4 has the EventsExecutor the nodes spin on (before it: the single-threaded one) -->
  <exec_depend version_gte="7.1.4">rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
