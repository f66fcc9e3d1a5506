<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>flexobs_ros</name>
  <version>0.1.0</version>
  <description>
    ROS helpers shared by the flexobs nodes: declaring validated, documented parameters
    (ParameterDescriptor with ranges and choices; errors that name the parameter).
  </description>
  <maintainer email="flexobs-dev@example.com">flexobs developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>python3-numpy</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
