"""Inertial odometry for cars: an error-state EKF on the real IMU with vehicle constraints (ROS-free core).

- :mod:`vift_ros.inertial.ekf`: the filter (state, propagation, non-holonomic and zero-velocity updates).
- :mod:`vift_ros.inertial.engine`: :class:`InertialOdometry`, the streaming push-one-step engine (like StreamingVIO).
- :mod:`vift_ros.inertial.alignment`: time-offset measurements (IMU vs ground truth, vs raw OXTS stamps).
"""
