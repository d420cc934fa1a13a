<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>vift_ros</name>
  <version>0.1.0</version>
  <description>
    VIFT (Causal Transformer for Fusion and Pose Estimation in Deep Visual Inertial Odometry) as a ROS 2 odometry node,
    with KITTI to rosbag2 conversion, replay, record, training and evaluation tools.
    PyTorch (torch==2.13.0), rosbags, evo, moderngl (vift_render_kitti) and openvino with nncf (precision int8) are
    required at run time; they have no
    rosdep keys and are installed with pip from requirements-pip.txt into a venv created with --system-site-packages
    (see README, "Install"), as is import-linter, which the tests run on the layer contract.
  </description>
  <maintainer email="vift_ros@example.com">vift_ros maintainers</maintainer>
  <license>MIT</license>

  <!-- Every key below is a ROS package or a rosdep key (ros/rosdistro rosdep/python.yaml); test/test_dependencies.py
       checks that every third-party import of vift_ros/, launch/ and test/ is covered by one of them or by
       requirements-pip.txt. -->

  <!-- ROS client library and the message packages the node, replay and record import. -->
  <depend>rclpy</depend>
  <depend>rcl_interfaces</depend>
  <depend>sensor_msgs</depend>
  <depend>nav_msgs</depend>
  <depend>geometry_msgs</depend>
  <depend>std_msgs</depend>
  <depend>std_srvs</depend>
  <depend>diagnostic_msgs</depend>
  <depend>builtin_interfaces</depend>
  <depend>rosgraph_msgs</depend>

  <!-- The Python tf2_ros module (TransformBroadcaster for odom -> base_link); tf2_msgs for replaying /tf_static. -->
  <exec_depend>tf2_ros_py</exec_depend>
  <exec_depend>tf2_msgs</exec_depend>

  <!-- launch/vift.launch.py -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>ament_index_python</exec_depend>

  <!-- Python libraries with rosdep keys (import name: numpy, cv2, PIL, scipy, tqdm, matplotlib). -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-pil</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>

  <!-- Tests (import name: pytest, yaml, ruamel.yaml, ament_flake8, ament_pep257). -->
  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-yaml</test_depend>
  <test_depend>python3-ruamel.yaml</test_depend>
  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
