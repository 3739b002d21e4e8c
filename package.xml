<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>slam_py</name>
  <version>0.1.0</version>
  <description>
    2D LiDAR SLAM in Python, a drop-in replacement for slam_toolbox: correlative scan
    matching, loop closure and a GTSAM pose graph, with slam_toolbox's parameters,
    topics, services and TF behaviour.
  </description>
  <maintainer email="slam_py@example.com">slam_py developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <!-- slam_toolbox's service types: slam_toolbox's own package where it is installed, else
       slam_py's copy in interfaces/slam_toolbox (see README, "On a robot"). -->
  <exec_depend>slam_toolbox</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- pip-only dependencies, without rosdep keys checked for Jazzy: gtsam==4.3.0,
       numba==0.68.1, rosbags==0.11.9 (pip install them; see README, "On a robot"). -->

  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
