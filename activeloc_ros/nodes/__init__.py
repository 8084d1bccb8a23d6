"""rclpy nodes: planner, stereo sensor, Kalman filter and robot simulator."""
