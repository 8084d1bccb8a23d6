"""
The one `main()` body every node shares: init, spin, and an orderly end.

The shutdown block of the ROS 2 demos, plus two start-up cases they do not meet: a signal
that arrives while the node is still being built (rclpy has already shut the context
down, so the constructor fails with 'context is invalid': a normal end, exit 0), and a bad
mission, policy file or start parameter (one fatal log line, exit 2, no traceback).
"""

import signal

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException


def _note_only(signum, frame) -> None:
    """Python-level SIGINT handler that raises nothing (rclpy shuts the context down)."""


def run_node(node_class, name: str, args=None) -> None:
    """Build `node_class()` and spin it until shutdown; see the module docstring."""
    # rclpy's own handler shuts the context down (spin then raises
    # ExternalShutdownException) and chains to the Python handler, whose default raises
    # KeyboardInterrupt wherever the interpreter is: inside rclpy that can leave a
    # half-built Task whose __del__ prints a traceback at exit. So the chained handler
    # only notes the signal.
    signal.signal(signal.SIGINT, _note_only)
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
