<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>slam_toolbox</name>
  <version>2.8.3</version>
  <description>
    slam_toolbox's service types (slam_toolbox/srv/...), rebuilt from their public
    definitions so that slam_py serves the same types where slam_toolbox is not installed.
    Interfaces only: no node. On a machine with slam_toolbox installed, its own package
    provides these types and this one must not be built (interfaces/COLCON_IGNORE).
  </description>
  <maintainer email="slam_py@example.com">slam_py developers</maintainer>
  <license>LGPL-2.1-or-later</license>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>
  <depend>geometry_msgs</depend>
  <depend>std_msgs</depend>
  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
