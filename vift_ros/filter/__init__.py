"""The error-state EKF, split by role: its configuration (``config``), state and covariance (``state``), the
strapdown propagation (``propagator``), the one update every measurement goes through (``update``), one module per
measurement (``updaters``) and the learned inertial cues (``cues``). The step per frame that decides which updates
run is :meth:`vift_ros.engines.inertial.InertialOdometry.push`."""
