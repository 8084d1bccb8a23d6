"""The world around the robot: occupancy maps, lines of sight and grid paths (issue 15)."""
