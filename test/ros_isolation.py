"""
Keep every ROS process of the test session on this host, and out of other sessions' way.

Imported by ``conftest.py`` before any test module (so before rclpy creates a participant)
and by the mission harness. :func:`isolate_environment` sets, unless the environment already
chose them:

* ``FASTDDS_BUILTIN_TRANSPORTS=SHM``: Fast DDS over shared memory only, no UDP/TCP socket;
* ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``: discovery never leaves the host, even for a
  test that asks for UDPv4 on purpose;
* ``ROS_DOMAIN_ID``: one claimed for this session alone (:func:`claimed_domain`);
* ``AMENT_PREFIX_PATH``: ``sys.prefix``, where a pip install puts the package's share/ files
  and ament index marker.

Child processes inherit the result. Tests that start nodes still claim a domain of their own
per run.
"""

import contextlib
import fcntl
import itertools
import os
import pathlib
import sys
import tempfile

TRANSPORT_VARIABLES = ('FASTDDS_BUILTIN_TRANSPORTS', 'FASTRTPS_DEFAULT_PROFILES_FILE',
                       'FASTDDS_DEFAULT_PROFILES_FILE', 'RMW_FASTRTPS_USE_QOS_FROM_XML')
DOMAINS = range(101, 233)  # above 1..100, which shells often pick; 232 is Fast DDS's largest
_DOMAIN_LOCKS = pathlib.Path(tempfile.gettempdir()) / 'activeloc_ros-test-domains'
_DOMAIN_STEP = itertools.count()
_SESSION = contextlib.ExitStack()


@contextlib.contextmanager
def claimed_domain():
    """
    Yield a ROS_DOMAIN_ID that no other test on this host uses until the block ends.

    Fast DDS shared memory reaches across network namespaces, so two test sessions (or
    xdist workers) in one domain would hear each other. Each id in :data:`DOMAINS` has a
    lock file; the first one this process can lock (starting from a pid-based offset) is
    held until the block ends, or the process exits.
    """
    _DOMAIN_LOCKS.mkdir(exist_ok=True)
    start = os.getpid() + 37 * next(_DOMAIN_STEP)
    for k in range(len(DOMAINS)):
        domain = DOMAINS[(start + k) % len(DOMAINS)]
        handle = open(_DOMAIN_LOCKS / f'{domain}.lock', 'w')
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            continue
        try:
            yield domain
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)
            handle.close()
        return
    raise RuntimeError(f'every ROS domain id in {DOMAINS} is in use on this host')


def isolate_environment(environ=os.environ) -> dict:
    """
    Set the session's DDS isolation in `environ` where it has not chosen its own.

    :return: {variable: value} of what was set (empty when the environment chose all).
    """
    chosen = {}
    if not any(environ.get(v) for v in TRANSPORT_VARIABLES):
        chosen['FASTDDS_BUILTIN_TRANSPORTS'] = 'SHM'
    if not environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE'):
        chosen['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    if not environ.get('ROS_DOMAIN_ID'):
        # Held until the session's process exits.
        chosen['ROS_DOMAIN_ID'] = str(_SESSION.enter_context(claimed_domain()))
    if not environ.get('AMENT_PREFIX_PATH'):
        chosen['AMENT_PREFIX_PATH'] = sys.prefix
    environ.update(chosen)
    return chosen


__all__ = ['DOMAINS', 'TRANSPORT_VARIABLES', 'claimed_domain', 'isolate_environment']
