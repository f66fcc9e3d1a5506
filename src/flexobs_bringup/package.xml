<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>flexobs_bringup</name>
  <version>0.1.0</version>
  <description>
    The flexobs demos: ./flexobs demo (plant + estimator as processes, a monitor, a summary)
    and ./flexobs demo --closed-loop (+ controller, against open loop); the process tools they
    share (process groups, priorities, ROS domain, the Fast DDS deep-queue profile).
  </description>
  <maintainer email="flexobs-dev@example.com">flexobs developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>flexobs_core</exec_depend>
  <exec_depend>flexobs_ros</exec_depend>
  <exec_depend>flexobs_msgs</exec_depend>
  <exec_depend>flexobs_estimator</exec_depend>
  <exec_depend>flexobs_plant</exec_depend>
  <exec_depend>flexobs_controller</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
