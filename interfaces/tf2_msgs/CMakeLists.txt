cmake_minimum_required(VERSION 3.16)
project(tf2_msgs)

find_package(ament_cmake REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(Python3 REQUIRED COMPONENTS Interpreter Development NumPy)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/TF2Error.msg"
  "msg/TFMessage.msg"
  "srv/FrameGraph.srv"
  DEPENDENCIES builtin_interfaces geometry_msgs
)

# The wheels' generator targets need their include directories fixed (see the file). A
# ROS 2 install needs no fix; where only this folder is copied into a workspace, the file is
# absent and skipped.
include(${CMAKE_CURRENT_LIST_DIR}/../rosidl_wheels.cmake OPTIONAL)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
