<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>ccisac_bs</name>
  <version>0.1.0</version>
  <description>CC-ISAC base station: V2EDA, echo synthesis and processing, beam management, MMFE tracking, and the BS nodes (no camera code).</description>
  <maintainer email="dev@ccisac.invalid">ccisac developers</maintainer>
  <license>Apache-2.0</license>

  <!-- Every key is a ROS 2 package or a rosdep key of rosdistro (rosdep/python.yaml); tests/packaging/test_package_xml.py
       checks them against the imports. The message packages and YAML come with ccisac_msgs_py. No camera code, no
       matplotlib, no OpenCV: a BS-only host installs msgs_py + bs. -->
  <exec_depend>ccisac_msgs_py</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-torch</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <!-- the reference Kalman filter the KF baseline is tested against (filterpy, pip through rosdep) -->
  <test_depend>python3-filterpy-pip</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
