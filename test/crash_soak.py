"""
Kill -9 soak of the four node processes: a mission completes and nothing fused is lost.

The small two-target mission of :mod:`mission_harness` runs with the four nodes as four
processes, each with its ``state_file``. At seeded random moments one node is SIGKILLed
(its whole process group) and started again at once with the same arguments; some kills of
the kf are timed to the planner's ``observe_target`` request (or the sensor's answer to it),
so that the picture is taken and its measurement published while the kf is down, or on its
way to it (a measurement in flight). At the end:

* the planner reports ``complete`` with no failed target;
* every target's number of fused measurements (the kf's state file) equals the hits of the
  sensor's own log (its state file), so no measurement was lost or fused twice;
* the planner counted no more measurements than the kf fused.

Run by ``test_crash_restart.py`` with a few kills; for the evidence of the README run it as a
script (it isolates DDS as the test session does: shared memory, this host only)::

    python test/crash_soak.py --runs 8 --kills 3 --in-flight 2 --seed 100
"""

import argparse
import json
import pathlib
import signal
import sys
import tempfile
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import mission_harness as h  # noqa: E402
import numpy as np  # noqa: E402

SCRIPTS = ('stereo_sensor_node', 'kf_node', 'planner_node', 'robot_sim_node')
IN_FLIGHT = 'kf_node@observe'  # a kf kill timed to an observe_target request


def _read(path, kind, mission):
    from activeloc_ros.persistence import read_state
    return read_state(path, kind, mission.sha256)


def kf_fused(path, mission):
    """Return {target: fused measurements} from a kf state file."""
    payload = _read(path, 'kf', mission)
    return {t['name']: int(t['counters']['fused']) for t in payload['targets']}


def sensor_hits(path, mission):
    """Return {target: hits} from a stereo_sensor state file."""
    payload = _read(path, 'stereo_sensor', mission)
    return {name: int(n) for name, n in payload['hits'].items()}


def planner_progress(path, mission):
    """Return (phase, per-target logs) from a planner state file (None before it exists)."""
    import os
    if not os.path.exists(path):
        return None, []
    payload = _read(path, 'planner', mission)
    return payload['node']['phase'], payload['planner']['targets']


def soak_run(folder, seed, kills_per_node=1, in_flight=1, time_scale=10.0, deadline=180.0,
             log=lambda msg: None):
    """
    Run one mission with kills; return a dict of what happened (module docstring).

    :param kills_per_node: SIGKILLs of each of the four nodes at random moments.
    :param in_flight: extra kf kills timed to an observe_target request.
    """
    from std_msgs.msg import String
    from activeloc_ros.mission.config import load_mission
    from activeloc_ros.nodes import interface
    folder = pathlib.Path(folder)
    mission_path = h.write_mission(folder, seed=seed)
    policy_path = h.write_policy(mission_path)
    mission = load_mission(mission_path)
    states = {s: str(folder / f'{s}.state.json') for s in SCRIPTS}
    params = {
        'stereo_sensor_node': {'mission': mission_path, 'seed': seed},
        'kf_node': {'mission': mission_path, 'seed': seed},
        'planner_node': {'mission': mission_path, 'policy_file': policy_path},
        'robot_sim_node': {'mission': mission_path, 'time_scale': float(time_scale),
                           'publish_rate_hz': 50.0},
    }
    args = {s: h.ros_args(**params[s], state_file=states[s]) for s in SCRIPTS}
    rng = np.random.default_rng([int(seed), 4242])
    plan = [s for s in SCRIPTS for _ in range(kills_per_node)] + [IN_FLIGHT] * in_flight
    plan = [plan[k] for k in rng.permutation(len(plan))]
    done = dict.fromkeys(SCRIPTS, 0)
    done[IN_FLIGHT] = 0
    started = time.monotonic()
    with h.claimed_domain() as domain, h.children() as procs, \
            h.fresh_context(domain_id=domain) as ctx:
        probe = h.make_probe(ctx)
        requests = []
        probe.create_subscription(String, interface.OBSERVE_TARGET_TOPIC,
                                  lambda msg: requests.append(time.monotonic()),
                                  interface.OBSERVE_TARGET_QOS)
        running = {}

        def start(script, tag):
            child = h.Child(script, args[script], domain, folder, tag=tag)
            procs.append(child)
            running[script] = child

        with h.spinning(ctx, probe) as executor:
            for script in SCRIPTS[:3]:
                start(script, f'{script}.0')
            # The robot last (the four-process test's rule): by then the others' links have
            # matched, and the planner cannot decide without a robot pose.
            assert h.wait_until(executor, probe, lambda: all(
                probe.estimates[n] for n in h.NAMES), timeout=30.0), \
                [(c.tag, c.stderr()[-500:]) for c in procs]
            start('robot_sim_node', 'robot_sim_node.0')
            for k, what in enumerate(plan):
                if probe.complete():
                    break
                script = 'kf_node' if what == IN_FLIGHT else what
                if what == IN_FLIGHT:
                    # The next request, or (if the probe has not matched the planner's
                    # request writer) the sensor's answer: its measurement is on its way.
                    def pictures():
                        return len(requests) + len(probe.named('stereo_sensor'))
                    seen = pictures()
                    if not h.wait_until(executor, probe, lambda: pictures() > seen
                                        or probe.complete(), timeout=30.0, period=0.001):
                        log(f'  no observe request in 30 s: {what} skipped')
                        continue
                    if probe.complete():
                        break
                else:
                    pause = float(rng.uniform(0.3, 1.5))
                    h.spin_for(executor, probe, pause)
                    if probe.complete():
                        break
                running[script].send(signal.SIGKILL)
                running[script].process.wait(timeout=10.0)
                done[what] += 1
                log(f'  {time.monotonic() - started:6.2f} s: kill -9 {what}')
                start(script, f'{script}.{k + 1}')
            # Complete by the planner's own record (its state file): the probe's view of
            # diagnostics, a busy volatile topic, may miss the one 'complete' status.
            complete = h.wait_until(executor, probe, lambda: probe.complete() or planner_progress(
                states['planner_node'], mission)[0] == 'complete', timeout=deadline, period=0.2)
        codes = {c.tag: c.stop(signal.SIGINT) for c in procs if c.process.poll() is None}
    errors = {c.tag: c.stderr()[-2000:] for c in procs if 'Traceback' in c.stderr()}
    result = {'seed': seed, 'complete': complete, 'kills': done, 'requests': len(requests),
              'seconds': round(time.monotonic() - started, 1), 'exit_codes': codes,
              'tracebacks': errors}
    if complete:
        logs = planner_progress(states['planner_node'], mission)[1]
        result['final'] = {
            'failed': ','.join(n for n, t in zip(h.NAMES, logs) if t['status'] == 'failed'),
            'measurements': sum(t['measurements'] for t in logs),
            'misses': sum(t['misses'] for t in logs)}
        result['fused'] = kf_fused(states['kf_node'], mission)
        result['hits'] = sensor_hits(states['stereo_sensor_node'], mission)
        result['refused'] = [c.tag for c in procs if 'state file refused' in c.stderr()]
    else:
        result['planner_states'] = probe.planner_states()[-3:]
        result['stderr'] = {c.tag: c.stderr()[-800:] for c in procs}
    return result


def check(result) -> list:
    """Return what is wrong with a soak_run result ([] if nothing)."""
    problems = []
    if not result['complete']:
        return [f'seed {result["seed"]}: mission not complete: {result}']
    final = result['final']
    if final.get('failed'):
        problems.append(f'failed targets {final["failed"]}')
    if result['fused'] != result['hits']:
        problems.append(f'kf fused {result["fused"]} != sensor hits {result["hits"]}')
    if final['measurements'] > sum(result['fused'].values()):
        problems.append(f'planner counted {final["measurements"]} measurements, kf fused '
                        f'{sum(result["fused"].values())}')
    if result['tracebacks']:
        problems.append(f'tracebacks: {result["tracebacks"]}')
    if result['refused']:
        problems.append(f'state files refused by {result["refused"]}')
    bad = {tag: code for tag, code in result['exit_codes'].items() if code != 0}
    if bad:
        problems.append(f'exit codes {bad}')
    return [f'seed {result["seed"]}: {p}' for p in problems]


def main(argv=None) -> int:
    """Run the soak: --runs missions with --kills kills per node each."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--runs', type=int, default=10)
    parser.add_argument('--kills', type=int, default=3, help='kills per node per run')
    parser.add_argument('--in-flight', type=int, default=2,
                        help='extra kf kills per run timed to an observe request')
    parser.add_argument('--seed', type=int, default=0, help='first seed')
    parser.add_argument('--time-scale', type=float, default=10.0)
    parser.add_argument('--keep', metavar='DIR', help="keep each run's logs and state files "
                        'in DIR/seed-N')
    options = parser.parse_args(argv)
    from ros_isolation import isolate_environment
    isolate_environment()
    totals, failures = {}, []
    for run in range(options.runs):
        seed = options.seed + run
        with tempfile.TemporaryDirectory(prefix='crash_soak_') as folder:
            if options.keep:
                folder = pathlib.Path(options.keep) / f'seed-{seed}'
                folder.mkdir(parents=True, exist_ok=True)
            result = soak_run(folder, seed, options.kills, options.in_flight,
                              options.time_scale, log=print)
        problems = check(result)
        failures += problems
        for what, n in result['kills'].items():
            totals[what] = totals.get(what, 0) + n
        print(json.dumps({k: result.get(k) for k in
                          ('seed', 'complete', 'seconds', 'kills', 'fused', 'hits')}))
        for problem in problems:
            print('PROBLEM', problem)
    print(f'kills per node over {options.runs} runs: {totals}')
    print(f'{len(failures)} problems')
    return 1 if failures else 0


if __name__ == '__main__':
    sys.exit(main())
