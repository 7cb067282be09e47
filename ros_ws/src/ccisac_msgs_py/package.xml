<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>ccisac_msgs_py</name>
  <version>0.1.0</version>
  <description>CC-ISAC topic contract: topic names, QoS, frames and angle conventions, domain objects and their
    conversions to common_interfaces messages, MCAP schema text, and the contract echo tool.</description>
  <maintainer email="dev@ccisac.invalid">ccisac developers</maintainer>
  <license>Apache-2.0</license>

  <!-- Every key is a ROS 2 package or a rosdep key of rosdistro (rosdep/python.yaml); tests/packaging/test_package_xml.py
       checks them against the imports. -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <!-- the message packages of the topic contract (topics.py names them; Topic.msg_class imports them by name) -->
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <!-- /tf and /tf_static (spatial.tf_message_class): on every Jazzy install, not in the PyPI wheels -->
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- pip-only (no rosdep key; pinned in requirements.lock): mcap, zstandard, lz4 -->

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>
  <!-- the reference reader of our MCAP files in the tests (rosbags, pip through rosdep) -->
  <test_depend>python3-rosbags-pip</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
