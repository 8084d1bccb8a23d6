"""
The one `main()` body every node shares: init, spin, and an orderly end.

The shutdown block of the ROS 2 demos, plus two start-up cases they do not meet: a signal
that arrives while the node is still being built (rclpy has already shut the context
down, so the constructor fails with 'context is invalid': a normal end, exit 0), and a bad
mission, policy file or start parameter (one fatal log line, exit 2, no traceback).
"""

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException


def run_node(node_class, name: str, args=None) -> None:
    """Build `node_class()` and spin it until shutdown; see the module docstring."""
    rclpy.init(args=args)
    # Build the executor rclpy.spin uses now, not after the node: one built after a
    # signal shut the context down fails, and its __del__ prints a traceback.
    rclpy.get_global_executor()
    node = None
    try:
        node = node_class()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as exc:
        if not rclpy.ok():
            pass  # SIGINT/SIGTERM while the node was starting: a normal end
        elif isinstance(exc, (ValueError, ParameterException)):
            rclpy.logging.get_logger(name).fatal(str(exc))
            raise SystemExit(2) from None
        else:
            raise
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
