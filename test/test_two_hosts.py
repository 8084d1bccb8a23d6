"""
Two hosts over UDPv4: the planner on host A; stereo_sensor, kf and robot_sim on host B.

The hosts are two network namespaces joined by a veth pair, made by
``scripts/two_hosts.sh --run`` inside a private network and mount namespace (DESIGN.md
section 5): its last command, ``cat`` on a pipe from this test, holds them, and every
process enters them with ``nsenter`` into that holder and ``ip netns exec A|B``. Every DDS
participant uses ``FASTDDS_BUILTIN_TRANSPORTS=UDPv4`` with subnet discovery in one claimed
ROS_DOMAIN_ID, so all traffic between A and B crosses the link and nothing reaches any
other network. The lossy run adds the script's nftables rule: 5 % of the packets arriving
over the link are dropped, on both hosts (both directions); its counters are checked
against that rate afterwards.

The small two-target mission of the harness runs across the link. A probe process on host
A (this file run as a script) waits until it hears the planner (A) and the kf's latched
estimates and the diagnostics of sensor and kf (B); then robot_sim starts, last, as in the
four-process test. The probe reports the planner's final status and the kf's fused count
of each target (from the kf's diagnostics, which cross the link too); waits are deadlines
on a pipe and on futures, no sleeps. A last test runs the documented rehearsal (the same
script without --run) to its end.

Where namespaces cannot be made (not root, no unshare/ip/nsenter, no nft for the lossy
run) the tests skip with the reason, unless ACTIVELOC_REQUIRE_NETNS=1 (CI as root): then
they fail.
"""

import contextlib
import json
import math
import os
import pathlib
import selectors
import shutil
import signal
import subprocess
import sys
import time

import mission_harness as h
import pytest
from ros_isolation import TRANSPORT_VARIABLES

pytestmark = pytest.mark.ros

SCRIPT = h.REPO_ROOT / 'scripts' / 'two_hosts.sh'
LOSS_PERCENT = 5
HOSTS_TIMEOUT = 15.0  # the holder has made both hosts
READY_TIMEOUT = 30.0  # the probe on A hears every node started so far
MISSION_TIMEOUT = 40.0  # robot_sim started -> the planner's 'complete' reaches the probe
TIME_SCALE = 1000.0


def _unavailable(reason):
    """Skip with `reason`, or fail where ACTIVELOC_REQUIRE_NETNS=1 (CI as root)."""
    if os.environ.get('ACTIVELOC_REQUIRE_NETNS') == '1':
        pytest.fail(f'ACTIVELOC_REQUIRE_NETNS=1 but {reason}')
    pytest.skip(reason)


def _check_tools(loss_percent):
    if os.geteuid() != 0:
        _unavailable('network namespaces need root')
    tools = ['unshare', 'nsenter', 'ip'] + (['nft'] if loss_percent else [])
    missing = [tool for tool in tools if shutil.which(tool) is None]
    if missing:
        _unavailable(f'not found: {", ".join(missing)} (Debian packages util-linux, '
                     f'iproute2, nftables)')


def _host_env(domain, folder):
    """Return the environment of a process on A or B: UDPv4, subnet discovery, `domain`."""
    env = {k: v for k, v in os.environ.items()
           if k not in TRANSPORT_VARIABLES and k != 'ROS_STATIC_PEERS'}
    env.update(FASTDDS_BUILTIN_TRANSPORTS='UDPv4', ROS_AUTOMATIC_DISCOVERY_RANGE='SUBNET',
               ROS_DOMAIN_ID=str(domain), ROS_LOG_DIR=str(pathlib.Path(folder) / 'ros_log'),
               PYTHONUNBUFFERED='1', RCUTILS_COLORIZED_OUTPUT='0')
    return env


def _read_line(stream, timeout):
    """Return the next line of a pipe (stripped), '' at its end, None after `timeout` s."""
    with selectors.DefaultSelector() as selector:
        selector.register(stream, selectors.EVENT_READ)
        if not selector.select(timeout):
            return None
    return stream.readline().decode('utf-8', errors='replace').strip()


class Hosts:
    """Hosts A and B, held by a process in their private namespaces."""

    def __init__(self, holder_pid, domain, folder):
        self.holder_pid, self.domain, self.folder = holder_pid, domain, pathlib.Path(folder)

    def enter(self, host):
        """Return the argv prefix that runs a command on `host` ('A' or 'B')."""
        return ['nsenter', f'--target={self.holder_pid}', '--net', '--mount',
                'ip', 'netns', 'exec', host]

    def counters(self, host):
        """Return {counter name: packets} of the loss table on `host`."""
        out = subprocess.run(self.enter(host) + ['nft', '-j', 'list', 'counters', 'table',
                                                 'inet', 'activeloc_loss'],
                             capture_output=True, text=True, timeout=10.0, check=True).stdout
        return {item['counter']['name']: item['counter']['packets']
                for item in json.loads(out)['nftables'] if 'counter' in item}


@contextlib.contextmanager
def two_hosts(folder, domain, loss_percent=0):
    """Yield Hosts made by the script (with `loss_percent` % loss on the link)."""
    _check_tools(loss_percent)
    argv = ['sh', str(SCRIPT)] + (['--loss', str(loss_percent)] if loss_percent else [])
    argv += ['--run', 'sh', '-c', 'echo ready && exec cat']
    stderr_path = pathlib.Path(folder) / 'holder.stderr'
    with open(stderr_path, 'wb') as err:
        holder = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                  stderr=err, start_new_session=True)
    try:
        line = _read_line(holder.stdout, HOSTS_TIMEOUT)
        if line != 'ready':
            holder.kill()
            holder.wait(timeout=5.0)
            _unavailable(f'cannot make the two hosts ({line!r}, exit {holder.returncode}): '
                         f'{stderr_path.read_text(errors="replace").strip()}')
        yield Hosts(holder.pid, domain, folder)
    finally:
        holder.stdin.close()  # cat ends, and the hosts with it
        try:
            holder.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            holder.kill()
            holder.wait(timeout=5.0)
        holder.stdout.close()


class HostChild(h.Child):
    """A node (console script) or the probe on host A or B; stops like h.Child."""

    def __init__(self, hosts, host, argv, tag, pipe_stdout=False):
        self.tag = tag
        self.stdout_path = hosts.folder / f'{tag}.stdout'
        self.stderr_path = hosts.folder / f'{tag}.stderr'
        self.argv = hosts.enter(host) + list(argv)
        with open(self.stdout_path, 'wb') as out, open(self.stderr_path, 'wb') as err:
            self.process = subprocess.Popen(
                self.argv, stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE if pipe_stdout else out, stderr=err,
                env=_host_env(hosts.domain, hosts.folder), cwd=str(hosts.folder),
                start_new_session=True, preexec_fn=h._restore_sigint)

    def event(self, timeout):
        """Return the next JSON line the probe writes, or None after `timeout` s or at EOF."""
        line = _read_line(self.process.stdout, timeout)
        return json.loads(line) if line else None


def _node(hosts, host, script, **params):
    return HostChild(hosts, host, h.command(script) + h.ros_args(**params),
                     h.NODE_NAMES[script])


def _failure(procs, what):
    return f'{what}; ' + '; '.join(f'{c.tag} (exit {c.process.poll()}): {c.stderr()[-600:]}'
                                   for c in procs)


def _run_mission(tmp_path, loss_percent):
    """Run the small mission across the link; return (probe result, seconds, counters)."""
    mission_path = h.write_mission(tmp_path)
    policy_path = h.write_policy(mission_path)
    with h.claimed_domain() as domain, two_hosts(tmp_path, domain, loss_percent) as hosts, \
            h.children() as procs:
        started = time.monotonic()
        probe = HostChild(hosts, 'A', [sys.executable, __file__, 'probe'], 'probe',
                          pipe_stdout=True)
        procs.append(probe)
        procs.append(_node(hosts, 'B', 'stereo_sensor_node', mission=mission_path, seed=5))
        procs.append(_node(hosts, 'B', 'kf_node', mission=mission_path, seed=5))
        procs.append(_node(hosts, 'A', 'planner_node', mission=mission_path,
                           policy_file=policy_path))
        ready = probe.event(READY_TIMEOUT + 5.0)
        assert ready and ready['event'] == 'ready', _failure(procs, f'probe said {ready}')
        ready_s = time.monotonic() - started
        start = time.monotonic()
        procs.append(_node(hosts, 'B', 'robot_sim_node', mission=mission_path,
                           time_scale=TIME_SCALE, publish_rate_hz=100.0))
        result = probe.event(MISSION_TIMEOUT + 5.0)
        seconds = time.monotonic() - start
        if result:
            result['ready_s'] = ready_s
        assert result and result['event'] == 'done', _failure(procs, f'probe said {result}')
        assert result['complete'], _failure(procs, f'not complete in {MISSION_TIMEOUT} s: '
                                                   f'{result}')
        counters = {host: hosts.counters(host) for host in 'AB'} if loss_percent else {}
        # The probe ends by itself once it has reported; the nodes are stopped with SIGINT.
        codes = {'probe': probe.process.wait(timeout=15.0)}
        codes.update({c.tag: c.stop(signal.SIGINT) for c in procs if c is not probe})
    assert codes == dict.fromkeys(codes, 0), _failure(procs, f'exit codes {codes}')
    for child in procs:
        assert 'Traceback' not in child.stderr(), (child.tag, child.stderr())
    return result, seconds, counters


def _check_result(result):
    planner = result['planner']
    assert planner['state'] == 'complete' and planner['failed'] == '', planner
    # Every target had at least one measurement fused by the kf on B, and the planner on A
    # counted as many (the kf's counters are cumulative: the largest one heard is the last).
    assert all(result['fused'].get(name, 0) >= 1 for name in h.NAMES), result['fused']
    assert int(planner['measurements']) == sum(result['fused'].values()), result


def _summary(result):
    planner = result['planner']
    rejected = [(v.get('target'), v.get('category'), v.get('reason'))
                for v in result['kf_rejected']]
    return (f'fused {result["fused"]}, {planner["decisions"]} decisions, {planner["misses"]} '
            f'misses, kf rejections {rejected}')


def test_mission_across_two_hosts(tmp_path):
    """The mission completes with the planner on A and the other nodes on B (clean link)."""
    result, seconds, _ = _run_mission(tmp_path, 0)
    _check_result(result)
    print(f'clean link: ready in {result["ready_s"]:.1f} s, complete in {seconds:.1f} s, '
          f'{_summary(result)}')


def test_mission_across_two_hosts_with_packet_loss(tmp_path):
    """With 5 % of the link's packets dropped both ways, the mission still completes."""
    result, seconds, counters = _run_mission(tmp_path, LOSS_PERCENT)
    _check_result(result)
    # The rule really dropped about 5 %: a binomial count within 4 standard deviations.
    seen = sum(c['seen'] for c in counters.values())
    dropped = sum(c['dropped'] for c in counters.values())
    p = LOSS_PERCENT / 100.0
    assert seen > 500, counters
    assert abs(dropped - p * seen) <= 4.0 * math.sqrt(seen * p * (1 - p)) + 1.0, counters
    print(f'{LOSS_PERCENT} % loss: ready in {result["ready_s"]:.1f} s, complete in '
          f'{seconds:.1f} s, {dropped} of {seen} packets dropped, {_summary(result)}')


def test_rehearsal_script_runs_to_completion(tmp_path):
    """The documented rehearsal (scripts/two_hosts.sh MISSION POLICY) ends with the mission."""
    _check_tools(0)
    mission_path = h.write_mission(tmp_path)
    policy_path = h.write_policy(mission_path)
    logs = tmp_path / 'logs'
    with h.claimed_domain() as domain:
        planner = h.command('planner_node')[0]
        if planner == sys.executable:
            pytest.skip('the node console scripts are not installed beside this interpreter')
        env = _host_env(domain, tmp_path)
        env.update(LOG_DIR=str(logs), TIME_SCALE=repr(TIME_SCALE),
                   ACTIVELOC_BIN=str(pathlib.Path(planner).parent))
        start = time.monotonic()
        try:
            done = subprocess.run(['sh', str(SCRIPT), '--until-complete', mission_path,
                                   policy_path], env=env, cwd=str(tmp_path), capture_output=True,
                                  text=True, timeout=MISSION_TIMEOUT + 20.0,
                                  start_new_session=True)
        except subprocess.TimeoutExpired as exc:
            raise AssertionError(f'the rehearsal did not end: {exc.stdout} {exc.stderr}')
    seconds = time.monotonic() - start
    if done.returncode == 3:
        _unavailable(done.stderr.strip())
    node_logs = {p.stem: p.read_text(errors='replace') for p in logs.glob('*.log')}
    assert done.returncode == 0, (done.stdout, done.stderr, node_logs)
    assert sorted(node_logs) == ['kf', 'planner', 'robot_sim', 'stereo_sensor'], node_logs
    assert 'mission complete' in node_logs['planner']
    for name, text in node_logs.items():
        assert 'Traceback' not in text, (name, text)
    print(f'rehearsal script: {seconds:.1f} s from start to the end of every node')


# --- the probe on host A (this file run as a script) -------------------------------------
def probe_main():
    """Report readiness, then the planner's end and the kf's fused counts, as JSON lines."""
    from rclpy.executors import SingleThreadedExecutor

    def say(**event):
        print(json.dumps(event), flush=True)

    domain = int(os.environ['ROS_DOMAIN_ID'])
    with h.fresh_context(domain_id=domain) as ctx:
        probe = h.make_probe(ctx)
        readers = {sub.topic_name: sub for sub in probe.subscriptions}
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(probe)
        try:
            def ready():
                # The planner (A), the kf's latched priors (B), and diagnostics of planner,
                # stereo_sensor and kf.
                return bool(all(probe.estimates[n] for n in h.NAMES)
                            and readers['/goal_pose'].get_publisher_count() >= 1
                            and readers['/diagnostics'].get_publisher_count() >= 3)

            if not h.wait_until(executor, probe, ready, timeout=READY_TIMEOUT, period=0.05):
                say(event='not ready', estimates={n: len(probe.estimates[n]) for n in h.NAMES},
                    goal_writers=readers['/goal_pose'].get_publisher_count(),
                    diagnostics_writers=readers['/diagnostics'].get_publisher_count())
                return 1
            say(event='ready')

            def fused():
                counts = {}
                for _, values in probe.named('kf'):
                    name = values.get('target', '')
                    counts[name] = max(counts.get(name, 0), int(values.get('fused', 0)))
                return counts

            def finished():
                # The planner's end, and every kf status it counted: under loss a status of
                # the kf may reach this probe after the planner's 'complete' does.
                final = [v for v in probe.planner_states() if v.get('state') == 'complete']
                counts = fused()
                return bool(final) and all(counts.get(n, 0) >= 1 for n in h.NAMES) and (
                    sum(counts.values()) >= int(final[-1].get('measurements', 0)))

            h.wait_until(executor, probe, finished, timeout=MISSION_TIMEOUT, period=0.05)
            states = probe.planner_states()
            final = [v for v in states if v.get('state') == 'complete']
            rejected = [v for _, v in probe.named('kf') if v.get('result') == 'rejected']
            say(event='done', complete=bool(final), fused=fused(),
                planner=final[-1] if final else (states[-1] if states else {}),
                kf_rejected=rejected, goals=len(probe.goals))
        finally:
            executor.shutdown()
            probe.destroy_node()
    return 0


if __name__ == '__main__' and sys.argv[1:] == ['probe']:
    sys.exit(probe_main())
