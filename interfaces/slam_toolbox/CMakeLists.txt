cmake_minimum_required(VERSION 3.16)
# slam_toolbox's service types, from their public definitions, for slam_py where slam_toolbox
# is not installed. Where it is, its own package serves these types: do not build this one.
project(slam_toolbox)

find_package(ament_cmake REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(std_msgs REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(Python3 REQUIRED COMPONENTS Interpreter Development NumPy)

rosidl_generate_interfaces(${PROJECT_NAME}
  "srv/AddSubmap.srv"
  "srv/Clear.srv"
  "srv/ClearQueue.srv"
  "srv/DeserializePoseGraph.srv"
  "srv/LoopClosure.srv"
  "srv/MergeMaps.srv"
  "srv/Pause.srv"
  "srv/Reset.srv"
  "srv/SaveMap.srv"
  "srv/SerializePoseGraph.srv"
  "srv/ToggleInteractive.srv"
  DEPENDENCIES geometry_msgs std_msgs
)

# The wheels' generator targets need their include directories fixed (see the file). A
# ROS 2 install needs no fix; where only this folder is copied into a workspace, the file is
# absent and skipped.
include(${CMAKE_CURRENT_LIST_DIR}/../rosidl_wheels.cmake OPTIONAL)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
