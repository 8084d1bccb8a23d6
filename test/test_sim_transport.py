"""
`activeloc sim` keeps DDS off the network unless the environment chooses a transport.

The process's sockets are read from /proc: a UDP or TCP socket of the process is one whose
inode appears in its network namespace's /proc/<pid>/net/{udp,udp6,tcp,tcp6} tables (the
same tables `ss` reads). The control case (FASTDDS_BUILTIN_TRANSPORTS=UDPv4, a user's
choice that sim must respect) shows the check sees sockets when there are some.
"""

import os
import signal
import time

from activeloc_ros.in_process import TRANSPORT_VARIABLES
import mission_harness as h
import pytest


def inet_socket_inodes(pid: int) -> set:
    """Return the inodes of the UDP and TCP sockets that process `pid` holds."""
    held = set()
    for fd in os.listdir(f'/proc/{pid}/fd'):
        try:
            link = os.readlink(f'/proc/{pid}/fd/{fd}')
        except FileNotFoundError:
            continue  # closed while we looked
        if link.startswith('socket:['):
            held.add(int(link[len('socket:['):-1]))
    inet = set()
    for table in ('udp', 'udp6', 'tcp', 'tcp6'):
        with open(f'/proc/{pid}/net/{table}', encoding='ascii') as fh:
            for line in fh.readlines()[1:]:
                inet.add(int(line.split()[9]))
    return held & inet


@pytest.mark.ros
@pytest.mark.parametrize('chosen', [None, 'UDPv4'])
def test_sim_opens_no_udp_or_tcp_socket_unless_asked(tmp_path, monkeypatch, chosen):
    mission_path = h.write_mission(tmp_path)
    policy_path = h.write_policy(mission_path)
    # sim's own default is under test, so the session's isolation (conftest) is lifted for
    # the child; the UDPv4 case keeps discovery on localhost.
    for variable in TRANSPORT_VARIABLES:
        if chosen is None or variable != 'ROS_AUTOMATIC_DISCOVERY_RANGE':
            monkeypatch.delenv(variable, raising=False)
    if chosen is not None:
        monkeypatch.setenv('FASTDDS_BUILTIN_TRANSPORTS', chosen)
    seen = set()
    with h.claimed_domain() as domain, h.children() as procs:
        # A slow robot keeps the mission running while the sockets are sampled.
        child = h.Child('activeloc', ['sim', mission_path, '--policy', policy_path,
                                      '--out', str(tmp_path / 'out'), '--quiet',
                                      '--time-scale', '0.1'], domain, tmp_path)
        procs.append(child)
        deadline = time.monotonic() + 30.0
        while "planner 'dp' ready" not in child.stderr():
            assert child.process.poll() is None, child.stderr()
            assert time.monotonic() < deadline, child.stderr()
            time.sleep(0.05)  # polling another process's log, with a deadline
        sample_until = time.monotonic() + 1.0
        while time.monotonic() < sample_until:  # discovery runs while the nodes start up
            seen |= inet_socket_inodes(child.pid)
            time.sleep(0.05)
        code = child.stop(signal.SIGINT)
    assert code == 0, child.stderr()
    assert 'Traceback' not in child.stderr()
    if chosen is None:
        assert not seen, f'{len(seen)} UDP/TCP sockets with the default transport'
    else:
        assert seen, 'no UDP socket although the environment chose UDPv4'
