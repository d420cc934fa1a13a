"""The ROS 2 layer: ``vift_node`` (node.py), ``vift_replay`` (replay.py), ``vift_record`` (record.py) and the
message <-> numpy conversions (conversions.py). The only part of vift_ros that imports rclpy."""
