<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>flexobs_controller</name>
  <version>0.1.0</version>
  <description>
    Example downstream controller of the flexobs estimate: tracks the semicircle with a
    rigid computed-torque feedforward, a joint PD on the estimated ERLS coordinates, tip-deflection
    compensation and active damping of the estimated tip elastic velocity, and publishes
    /flexobs/torque_commands (std_msgs/Float64MultiArray, ros2_control forward-command
    convention). Thin ROS adapter of flexobs_core.control.tracking (its closed-loop demo: flexobs_bringup).
  </description>
  <maintainer email="flexobs-dev@example.com">flexobs developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>flexobs_core</exec_depend>
  <exec_depend>flexobs_ros</exec_depend>
  <exec_depend>flexobs_msgs</exec_depend>
  <exec_depend>flexobs_estimator</exec_depend>
  <exec_depend>flexobs_plant</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
