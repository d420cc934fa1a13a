<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>vift_ros</name>
  <version>0.1.0</version>
  <description>
    VIFT (Causal Transformer for Fusion and Pose Estimation in Deep Visual Inertial Odometry) as a ROS 2 odometry node,
    with KITTI to rosbag2 conversion, replay, record, training and evaluation tools.
    PyTorch (torch==2.13.0), rosbags and evo are required at run time; they have no rosdep keys and are installed
    with pip from requirements.txt (see README).
  </description>
  <maintainer email="vift_ros@example.com">vift_ros maintainers</maintainer>
  <license>MIT</license>

  <depend>rclpy</depend>
  <depend>sensor_msgs</depend>
  <depend>nav_msgs</depend>
  <depend>geometry_msgs</depend>
  <depend>std_msgs</depend>
  <depend>std_srvs</depend>
  <depend>diagnostic_msgs</depend>
  <depend>builtin_interfaces</depend>
  <depend>rosgraph_msgs</depend>

  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>tf2_ros</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
