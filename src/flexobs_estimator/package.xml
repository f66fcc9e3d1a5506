<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>flexobs_estimator</name>
  <version>0.1.0</version>
  <description>
    State estimator node of flexobs: groups the plant's measurement streams by stamp and runs
    the reduced-order EKF (flexobs_core.estimation.estimator), publishing the flexible state, joint
    states, tip pose with covariance, status and diagnostics. Also the Python bringup
    (./flexobs demo) and the bag tools.
  </description>
  <maintainer email="flexobs-dev@example.com">flexobs developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>flexobs_core</exec_depend>
  <exec_depend>flexobs_ros</exec_depend>
  <exec_depend>flexobs_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
