<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>activeloc_ros</name>
  <version>0.1.0</version>
  <description>
    Active localization of static point targets with a mobile stereo camera: hierarchical
    (local and global) dynamic-programming planner, stereo sensor model, Kalman filter and
    robot simulator as rclpy nodes, plus an offline policy precompute CLI.
  </description>
  <!-- Nobody maintains this package. The address is in the reserved .invalid domain
       (RFC 2606): it reaches no one and is not a contact. -->
  <maintainer email="unmaintained@activeloc-ros.invalid">unmaintained</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-pil</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>

  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
