<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>flexobs_plant</name>
  <version>0.1.0</version>
  <description>
    Real-time plant node: the full-order flexible model of the mechanism, integrated at 0.1 ms
    and paced to the wall clock, publishing its noisy, quantised sensors at 500 Hz (and its
    ground truth, for evaluation). Thin ROS adapter of flexobs_core.simulation.plant.
  </description>
  <maintainer email="flexobs-dev@example.com">flexobs developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>flexobs_core</exec_depend>
  <exec_depend>flexobs_ros</exec_depend>
  <exec_depend>flexobs_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
