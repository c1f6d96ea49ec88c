<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>ltdm_bringup</name>
  <version>0.1.0</version>
  <description>Launch files, parameter files and the `ltdm` command that runs whole LTDM-Arm experiments.</description>
  <maintainer email="ltdm-arm@example.org">LTDM-Arm maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>ltdm_msgs_py</exec_depend>
  <exec_depend>ltdm_sim</exec_depend>
  <exec_depend>ltdm_driver</exec_depend>
  <exec_depend>ltdm_control</exec_depend>
  <!-- 7.1.4 has the EventsExecutor the nodes spin on (before it: the single-threaded one) -->
  <exec_depend version_gte="7.1.4">rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-numpy</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
