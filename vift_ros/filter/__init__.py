"""The error-state EKF (``ekf``) and the learned inertial cues it is updated with (``cues``)."""
