"""
Session set-up shared by every test module.

Before any test module imports rclpy, the session isolates DDS (``ros_isolation``): shared
memory only, localhost discovery, a domain id of its own and the venv's ament prefix, unless
the environment already chose them. So the suite is safe to run on any machine, with or
without a network namespace around it.
"""

import ros_isolation

ISOLATION = ros_isolation.isolate_environment()


def pytest_report_header(config):
    """Say which isolation the session chose (or that the environment chose it)."""
    if not ISOLATION:
        return 'ROS isolation: chosen by the environment'
    return 'ROS isolation: ' + ', '.join(f'{k}={v}' for k, v in sorted(ISOLATION.items()))
