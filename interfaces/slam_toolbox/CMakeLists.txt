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

# The Python wheels export *__rosidl_generator_py targets whose include directories name
# the interpreter of the machine that built them (/opt/python/...), which stops the generate
# step. After all packages are found, point every such imported target at this
# interpreter's Python and NumPy headers instead.
get_directory_property(_imported IMPORTED_TARGETS)
foreach(_target IN LISTS _imported)
  if(_target MATCHES "__rosidl_generator_py$")
    get_target_property(_dirs ${_target} INTERFACE_INCLUDE_DIRECTORIES)
    set(_kept ${Python3_INCLUDE_DIRS} ${Python3_NumPy_INCLUDE_DIRS})
    foreach(_dir IN LISTS _dirs)
      if(EXISTS "${_dir}")
        list(APPEND _kept "${_dir}")
      endif()
    endforeach()
    set_target_properties(${_target} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${_kept}")
  endif()
endforeach()

ament_export_dependencies(rosidl_default_runtime)
ament_package()
