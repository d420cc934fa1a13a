"""From messages' contents to odometry, without ROS: the IMU buffer (``imu``), frame scheduling (``scheduler``),
the odometry frames and covariances (``odometry``) and the node's engine set-up (``setup``)."""
