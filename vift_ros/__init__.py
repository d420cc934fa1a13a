"""vift_ros: VIFT deep visual-inertial odometry for ROS 2 (ROS-free core plus a thin rclpy layer)."""

__version__ = '0.1.0'
