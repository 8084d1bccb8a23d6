"""
The one `main()` body every node shares: init, spin, and an orderly end.

The shutdown block of the ROS 2 demos, plus two start-up cases they do not meet: a signal
that arrives while the node is still being built (rclpy has already shut the context
down, so the constructor fails with 'context is invalid': a normal end, exit 0), and a bad
mission, policy file or start parameter (one fatal log line, exit 2, no traceback).

A shutdown watchdog bounds the end: if the process has not finished SHUTDOWN_GRACE_S after
SIGINT or SIGTERM, it writes one warning line and every thread's stack to stderr and exits
with 0. Seen about once in a hundred test runs: a kf_node still alive 15 s after SIGINT
while its peers were stopping, not reproduced on demand; the stacks say where, next time.
"""

import faulthandler
import os
import signal
import sys
import threading

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException


SHUTDOWN_GRACE_S = 5.0


def _note_only(signum, frame) -> None:
    """Python-level signal handler that raises nothing (rclpy shuts the context down)."""


def _start_shutdown_watchdog(name: str) -> threading.Event:
    """
    Exit the process SHUTDOWN_GRACE_S after SIGINT/SIGTERM unless the returned event is set.

    The C-level signal handler writes the signal number to the wakeup fd even while the main
    thread is blocked in native code, so a thread reading that pipe wakes whatever the main
    thread is doing.
    """
    finished = threading.Event()
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)
    signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)

    def watch():
        stop = {int(signal.SIGINT), int(signal.SIGTERM)}
        while not stop.intersection(os.read(read_fd, 64)):
            pass
        grace_s = SHUTDOWN_GRACE_S
        if finished.wait(grace_s):
            return
        sys.stderr.write(f'[WARN] [{name}]: shutdown did not finish within {grace_s} s of the '
                         f'signal; exiting (stacks follow)\n')
        faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
        sys.stderr.flush()
        os._exit(0)

    threading.Thread(target=watch, name='shutdown-watchdog', daemon=True).start()
    return finished


def run_node(node_class, name: str, args=None) -> None:
    """Build `node_class()` and spin it until shutdown; see the module docstring."""
    # rclpy's own handler shuts the context down (spin then raises
    # ExternalShutdownException) and chains to the Python handler, whose default raises
    # KeyboardInterrupt wherever the interpreter is: inside rclpy that can leave a
    # half-built Task whose __del__ prints a traceback at exit. So the chained handler
    # only notes the signal.
    signal.signal(signal.SIGINT, _note_only)
    # A Python-level SIGTERM handler too, so that rclpy chains to it and the C-level handler
    # behind it wakes the watchdog (SIG_DFL would not).
    signal.signal(signal.SIGTERM, _note_only)
    finished = _start_shutdown_watchdog(name)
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
        finished.set()
