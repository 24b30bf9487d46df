cmake_minimum_required(VERSION 3.8)
project(rig_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(std_msgs REQUIRED)

# The same definitions as protocol/msg/rig_msgs (tests/test_ros2_package.py keeps them identical).
rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/CommandResult.msg"
  "msg/Contact.msg"
  "msg/ControllerStatus.msg"
  "msg/DeckInfo.msg"
  "msg/Delivery.msg"
  "msg/Event.msg"
  "msg/FlowTracks.msg"
  "msg/GroundCommand.msg"
  "msg/InputStats.msg"
  "msg/KeyValue.msg"
  "msg/LinkState.msg"
  "msg/LinkStatus.msg"
  "msg/LockstepAck.msg"
  "msg/LockstepStep.msg"
  "msg/OpticalFlow.msg"
  "msg/Published.msg"
  "msg/RejectCount.msg"
  "msg/Rejected.msg"
  "msg/ThrustCommand.msg"
  "msg/TopicInput.msg"
  DEPENDENCIES builtin_interfaces geometry_msgs std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
