<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>pm_description</name>
  <version>0.1.0</version>
  <description>Pure core of pm-ilc (no rclpy): the pneumatic-muscle plant models (1) and (2), the valve, periodic reference trajectories and lead-ins, the scenario schema, the interface contract (topic names, types, units, QoS as data), the rig URDF and the shipped scenarios.</description>
  <maintainer email="pm-ilc@example.com">pm-ilc maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
