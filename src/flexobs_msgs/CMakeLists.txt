cmake_minimum_required(VERSION 3.8)
project(flexobs_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)

# Add new interfaces here (the round-trip tests in tests/ pick up every msg/*.msg).
rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/CurvatureArray.msg"
  "msg/FlexState.msg"
  "msg/EstimatorStatus.msg"
  DEPENDENCIES std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
