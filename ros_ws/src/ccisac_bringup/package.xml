<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>ccisac_bringup</name>
  <version>0.1.0</version>
  <description>CC-ISAC system: the graph spec and launcher, the demo, the offline study of Sec. VI and the evaluation of recordings, the simulator of training tables, figures.</description>
  <maintainer email="dev@ccisac.invalid">ccisac developers</maintainer>
  <license>Apache-2.0</license>

  <!-- Every key is a ROS 2 package or a rosdep key of rosdistro (rosdep/python.yaml); tests/packaging/test_package_xml.py
       checks them against the imports (of the package and of launch/ccisac.launch.py). -->
  <exec_depend>ccisac_msgs_py</exec_depend>
  <exec_depend>ccisac_camera</exec_depend>
  <exec_depend>ccisac_bs</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <!-- launch/ccisac.launch.py, run by `ros2 launch` (ros2launch) -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>ros2launch</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-torch</exec_depend>
  <!-- pip-only (no rosdep key; pinned in requirements.lock): foxglove-sdk, distributed -->

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-rosbags-pip</test_depend>
  <!-- the WebSocket client of the Foxglove bridge test -->
  <test_depend>python3-websockets</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
