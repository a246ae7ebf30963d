<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>pm_description</name>
  <version>0.1.0</version>
  <description>Core of pm-ilc: pneumatic-muscle plant models, reference trajectories, the scenario schema, the interface contract and the rig URDF, all pure Python; ros_shell holds the rclpy adapters the nodes share.</description>
  <maintainer email="pm-ilc@example.com">pm-ilc maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- Only pm_description.ros_shell (the rclpy adapters the nodes share) uses these;
       every other module of pm_description is pure Python and imports no rclpy. -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
