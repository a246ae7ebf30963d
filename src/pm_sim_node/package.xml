<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>pm_sim_node</name>
  <version>0.1.0</version>
  <description>ROS 2 simulator node of the pneumatic-muscle plant (pm_description's models at the scenario's sample rate, lockstep or realtime), and the plant-side loop logic it shares with a hardware driver.</description>
  <maintainer email="pm-ilc@example.com">pm-ilc maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>pm_description</exec_depend>
  <exec_depend>pm_ros_common</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
