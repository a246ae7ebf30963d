<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>pm_reference</name>
  <version>0.1.0</version>
  <description>ROS 2 node publishing the periodic reference trajectory of a pm-ilc scenario (latched) and the reference point of every state sample.</description>
  <maintainer email="pm-ilc@example.com">pm-ilc maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>pm_description</exec_depend>
  <exec_depend>pm_ros_common</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
