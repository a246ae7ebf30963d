<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>pm_bringup</name>
  <version>0.1.0</version>
  <description>Bring-up of a pm-ilc trial from one command (simulator or rig driver, reference, controller, recorder as processes; no launch), and pm_ilc_ctl for the controller's status, reset and parameters from a terminal.</description>
  <maintainer email="pm-ilc@example.com">pm-ilc maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>pm_description</exec_depend>
  <exec_depend>pm_ros_common</exec_depend>
  <exec_depend>pm_ilc_controller</exec_depend>
  <exec_depend>pm_reference</exec_depend>
  <exec_depend>pm_sim_node</exec_depend>
  <exec_depend>pm_rig_driver</exec_depend>
  <exec_depend>pm_bag</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
