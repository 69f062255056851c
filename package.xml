<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>isps_ros</name>
  <version>0.1.0</version>
  <description>
    Trial-efficient policy search with importance sampling over all past trials,
    generalized minimum-variance baselines and an ESS-bounded memory search
    (Tang and Abbeel, NIPS 2010), as a ROS 2 learner node plus one simulator node per testbed
    and a simulator node for any Gymnasium environment.
  </description>
  <maintainer email="isps@example.com">isps_ros developers</maintainer>
  <license>Apache-2.0</license>

  <!-- Every module the code imports (test/test_package_xml.py checks this list against
       the imports).  Keys ending in -pip, and mcap-ros2-support, are rosdep pip keys:
       rosdep installs them with pip.  MuJoCo (for gym:InvertedPendulum-v5 and the other
       MuJoCo tasks), cma and scikit-optimize (the cmaes and bo comparators) have no rosdep
       key: README, "colcon". -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>mcap-ros2-support</exec_depend>
  <exec_depend>python3-gymnasium-pip</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-pytest-timeout</test_depend>
  <test_depend>python3-matplotlib</test_depend>
  <test_depend>python3-colcon-common-extensions</test_depend>
  <test_depend>python3-hypothesis</test_depend>
  <!-- rosbags (an independent bag reader in the tests), cma and scikit-optimize: PyPI only, see README. -->

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
