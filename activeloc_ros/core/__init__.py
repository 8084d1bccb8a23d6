"""Numerical core: sensor model, Kalman filter, covariance set, planners (no rclpy)."""
