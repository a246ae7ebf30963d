<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>pm_ilc_controller</name>
  <version>0.1.0</version>
  <description>Robust BLF-ILC controller of a pneumatic muscle with constraints: the pure law (4)-(6) and its preconditions, the baselines, learning buffers, safety rules, per-iteration metrics and the offline simulation, and the ROS 2 controller node that adapts them to the topics.</description>
  <maintainer email="pm-ilc@example.com">pm-ilc maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>pm_description</exec_depend>
  <exec_depend>pm_ros_common</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
