<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>pm_rig_driver</name>
  <version>0.1.0</version>
  <description>ROS 2 driver node for a real pneumatic-muscle rig (valve and length sensor behind a serial board): the serial line protocol, device backends, the driver node in the simulator's place, and a board emulator on a pty.</description>
  <maintainer email="pm-ilc@example.com">pm-ilc maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>pm_description</exec_depend>
  <exec_depend>pm_ros_common</exec_depend>
  <exec_depend>pm_sim_node</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>python3-serial</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
