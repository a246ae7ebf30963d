<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>pm_ilc_tools</name>
  <version>0.1.0</version>
  <description>Offline tools of pm-ilc (no ROS graph): the paper's reproduction, the comparison of laws, gain sweeps, robustness studies on Dask, the analysis of recorded bags and the figures.</description>
  <maintainer email="pm-ilc@example.com">pm-ilc maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>pm_description</exec_depend>
  <exec_depend>pm_ilc_controller</exec_depend>
  <exec_depend>pm_bag</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-mcap-pip</exec_depend>
  <exec_depend>python3-distributed</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
