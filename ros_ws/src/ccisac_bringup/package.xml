<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>ccisac_bringup</name>
  <version>0.1.0</version>
  <description>CC-ISAC system: the graph spec and launcher, the demo, the offline study of Sec. VI and the evaluation of recordings, the simulator of training tables, figures.</description>
  <maintainer email="dev@ccisac.invalid">ccisac developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>ccisac_msgs_py</exec_depend>
  <exec_depend>ccisac_camera</exec_depend>
  <exec_depend>ccisac_bs</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-torch</exec_depend>
  <!-- pinned in requirements.lock -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
