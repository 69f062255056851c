<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>isps_ros</name>
  <version>0.1.0</version>
  <description>
    Trial-efficient policy search with importance sampling over all past trials,
    generalized minimum-variance baselines and an ESS-bounded memory search
    (Tang and Abbeel, NIPS 2010), as a ROS 2 learner node plus one simulator node per testbed.
  </description>
  <maintainer email="isps@example.com">isps_ros developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <!-- mcap and mcap-ros2-support are installed from PyPI (see README). -->

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
