# Shared by the interface packages here, built into .venv from the ROS 2 wheels.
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
