<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>pm_foxglove_bridge</name>
  <version>0.1.0</version>
  <description>A live view of a trial: the bridge node that serves the trial's contract topics (raw CDR, decimated for display) over the Foxglove WebSocket protocol with foxglove-sdk, and the Foxglove layout that plots them.</description>
  <maintainer email="pm-ilc@example.com">pm-ilc maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>pm_description</exec_depend>
  <exec_depend>pm_ros_common</exec_depend>
  <exec_depend>pm_ilc_controller</exec_depend>
  <exec_depend>pm_bag</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>python3-foxglove-sdk-pip</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
