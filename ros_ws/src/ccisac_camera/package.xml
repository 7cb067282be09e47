<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>ccisac_camera</name>
  <version>0.1.0</version>
  <description>CC-ISAC Task A: synthetic airspace, camera rendering, UAV detector, DeepSense 6G import, scene and camera nodes.</description>
  <maintainer email="dev@ccisac.invalid">ccisac developers</maintainer>
  <license>Apache-2.0</license>

  <!-- Every key is a ROS 2 package or a rosdep key of rosdistro (rosdep/python.yaml); tests/packaging/test_package_xml.py
       checks them against the imports. The other message packages and YAML come with ccisac_msgs_py. -->
  <exec_depend>ccisac_msgs_py</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-torch</exec_depend>
  <!-- pip-only (no rosdep key; pinned in requirements.lock): onnx, onnxruntime -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
