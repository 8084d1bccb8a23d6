"""
The nodes' shared main() body: the shutdown watchdog bounds how long a stop can take.

Child processes run a node whose teardown hangs, or none at all; SIGINT and SIGTERM must end
them within the grace period plus a margin, with exit 0 and the watchdog's warning, and a
process that ends in time must not print it.
"""

import signal
import subprocess
import sys
import textwrap
import time

import mission_harness as h
import pytest

HANGING_NODE = textwrap.dedent("""
    import sys, time
    from rclpy.node import Node
    from activeloc_ros.nodes import runner
    runner.SHUTDOWN_GRACE_S = 1.0

    class Hangs(Node):
        def __init__(self):
            super().__init__('hangs')
            self.create_timer(0.05, lambda: print('spinning', flush=True))

        def destroy_node(self):
            time.sleep(60)  # a teardown that never ends

    runner.run_node(Hangs, 'hangs')
""")


def _start(folder, code, domain):
    script = folder / 'child.py'
    script.write_text(code, encoding='utf-8')
    env = dict(h.os.environ, ROS_DOMAIN_ID=str(domain), PYTHONPATH=str(h.REPO_ROOT))
    return subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, cwd=str(folder),
                            start_new_session=True, preexec_fn=h._restore_sigint)


def _signal_and_wait(folder, code, signum):
    """Start `code`, signal it once it spins; return (exit code, seconds to exit, stderr)."""
    with h.claimed_domain() as domain:
        proc = _start(folder, code, domain)
        try:
            assert proc.stdout.readline().strip() == 'spinning', proc.stderr.read()
            sent = time.monotonic()
            h.os.killpg(proc.pid, signum)
            exit_code = proc.wait(timeout=10.0)
            took = time.monotonic() - sent
        finally:
            if proc.poll() is None:
                h.os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        return exit_code, took, proc.stderr.read()


@pytest.mark.ros
@pytest.mark.parametrize('signum', [signal.SIGINT, signal.SIGTERM])
def test_a_hanging_teardown_ends_within_the_grace_period(tmp_path, signum):
    code, took, err = _signal_and_wait(tmp_path, HANGING_NODE, signum)
    assert code == 0, err
    assert 1.0 <= took < 5.0, f'{took:.2f} s'
    assert 'shutdown did not finish within 1.0 s of the signal' in err
    assert 'shutdown-watchdog' in err or 'Thread 0x' in err  # the stacks were dumped


@pytest.mark.ros
def test_a_normal_stop_prints_no_watchdog_warning(tmp_path):
    code = HANGING_NODE.replace('time.sleep(60)  # a teardown that never ends',
                                'super().destroy_node()')
    exit_code, took, err = _signal_and_wait(tmp_path, code, signal.SIGINT)
    assert exit_code == 0, err
    assert took < 1.0, f'{took:.2f} s'
    assert 'shutdown did not finish' not in err and 'Traceback' not in err, err
