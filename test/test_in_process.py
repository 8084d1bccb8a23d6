"""
``activeloc sim`` (``in_process.py``): refusals and signals around the in-process run.

Every kind of bad policy file (conftest ``bad_policy``) makes ``activeloc sim --policy``
exit 2 with the planner node's own message and write no summary; a SIGTERM that arrives
while the policy is being solved still writes an incomplete summary and restores the
caller's handler. The first runs the console script as a child process in a ROS domain of
its own, the second calls ``run_sim`` with the solve replaced; DDS stays on this host
(``conftest.py``). SIGINT / SIGTERM mid-mission: ``test_node_signals.py``.
"""

import json
import os
import signal
import time

import mission_harness as h
import pytest

pytestmark = pytest.mark.ros


def test_activeloc_sim_refuses_bad_policy_file(tmp_path, bad_policy):
    mission_path, policy_path, words = bad_policy
    message = h.planner_error(mission_path, policy_path)
    out = tmp_path / 'out'
    with h.claimed_domain() as domain, h.children() as procs:
        child = h.Child('activeloc', ['sim', mission_path, '--policy', policy_path, '--out',
                                      str(out), '--quiet'], domain, tmp_path)
        procs.append(child)
        code = child.process.wait(timeout=60.0)
    stderr = child.stderr()
    assert code == 2, (code, stderr)
    assert f'error: {message}\n' in stderr, (message, stderr)
    assert words in stderr
    assert 'Traceback' not in stderr
    assert not (out / 'summary.json').exists()


@pytest.mark.ros
def test_sim_stopped_while_it_solves_still_writes_an_incomplete_summary(tmp_path, monkeypatch):
    from activeloc_ros import in_process, offline
    mission_path = h.write_mission(tmp_path)

    def solve_then_get_signalled(mission, log=print):
        os.kill(os.getpid(), signal.SIGTERM)  # arrives while the policy is being solved
        raise AssertionError('the signal should have stopped the solve')

    monkeypatch.setattr(offline, 'cached_policy', solve_then_get_signalled)
    before = signal.getsignal(signal.SIGTERM)
    with h.claimed_domain() as domain:
        # run_sim reads the domain from the environment: one claimed for this test.
        monkeypatch.setenv('ROS_DOMAIN_ID', str(domain))
        summary = in_process.run_sim(mission_path, None, str(tmp_path / 'out'), progress=False)
    assert summary['completed'] is False
    assert summary['interrupted_by'] == 'SIGTERM'
    assert summary['steps'] == 0
    written = json.loads((tmp_path / 'out' / 'summary.json').read_text())
    assert written['completed'] is False and written['done_reason'] == 'interrupted by SIGTERM'
    assert [t['status'] for t in written['targets']] == ['unobserved'] * len(h.NAMES)
    assert signal.getsignal(signal.SIGTERM) is before  # the caller's handler is back


def test_an_interrupted_sim_resumes_from_its_state_files(tmp_path):
    """
    Cut short (its timeout), a run with resume completes the same mission.

    Nothing is redone and nothing lost; without resume a run starts afresh and is the
    uninterrupted run.
    """
    from activeloc_ros.in_process import run_sim
    from activeloc_ros.mission.config import load_mission
    from activeloc_ros.persistence import read_state
    mission_path = h.write_mission(tmp_path, seed=2)
    policy_path = h.write_policy(mission_path)
    common = {'seed': 2, 'noise': 'gaussian', 'time_scale': 10.0, 'progress': False}
    tic = time.perf_counter()
    full = run_sim(mission_path, policy_path, str(tmp_path / 'full'), **common)
    took = time.perf_counter() - tic
    assert full['completed']
    out = str(tmp_path / 'cut')
    # cut half way through, whatever the machine's speed: a fixed 1.5 s cut the 1.8 s
    # mission of a busy machine, and let a quick one finish
    cut = run_sim(mission_path, policy_path, out, timeout_s=0.5 * took, **common)
    assert not cut['completed'] and 0 < cut['steps'] < full['steps']
    resumed = run_sim(mission_path, policy_path, out, resume=True, **common)
    assert resumed['completed']
    # The resumed run goes on from the cut one: its path starts with the cut one's, and
    # every measurement the sensor took was fused once.
    assert resumed['path'][:len(cut['path'])] == cut['path']
    sha = load_mission(mission_path).sha256
    hits = read_state(f'{out}/state/stereo_sensor.json', 'stereo_sensor', sha)['hits']
    assert {t['name']: t['measurements'] for t in resumed['targets']} == hits
    # Afresh (no --resume): the state files are removed first; the uninterrupted run again.
    again = run_sim(mission_path, policy_path, out, **common)
    assert again['path'] == full['path'] and again['steps'] == full['steps']


@pytest.mark.ros
def test_sim_with_a_camera_is_the_direct_loops_mission(tmp_path):
    """`activeloc sim --detections all --clutter 1`: the direct loop's mission, counted alike."""
    from activeloc_ros.direct_loop import run_mission
    from activeloc_ros.in_process import run_sim
    from activeloc_ros.mission.config import load_mission
    from activeloc_ros.planners.registry import make_planner
    from activeloc_ros.solver.policy_file import load_policy
    mission_path = h.write_mission(tmp_path, seed=3)
    policy_path = h.write_policy(mission_path)
    summary = run_sim(mission_path, policy_path, str(tmp_path / 'out'), seed=3,
                      noise='gaussian', time_scale=50.0, progress=False, detections='all',
                      clutter_rate=1.0)
    mission = load_mission(mission_path)
    direct = run_mission(mission, make_planner('dp', mission, load_policy(policy_path)),
                         seed=3, noise='gaussian', estimator='world', detections='all',
                         clutter_rate=1.0)
    assert summary['completed'] and summary['steps'] == direct.steps
    assert direct.detections.clutter > 0
    for got, want in zip(summary['targets'], direct.targets):
        assert got['measurements'] == want.measurements  # every picture that measured it
        assert got['final_estimate'] == pytest.approx(want.final_estimate, abs=1e-7)
