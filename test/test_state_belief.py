"""
Crash-safe belief state: a belief restored from its JSON state continues exactly.

An original TargetBelief runs a random sequence of detections and misses (search phase,
hand-over, filter, misses that re-open the search, restarts, pose covariances); at a random
step its state goes through ``json.loads(json.dumps(...))`` into a second belief built with
another prior (so nothing of its own survives). From then on both get the same inputs, and
after every step their phase, x, P, sample clouds and update outcomes must be equal bit
for bit. Refusals: a state of another configuration, or malformed in any field, raises
StateError naming the field and leaves the belief as it was.
"""

import copy
import json
import math

from activeloc_ros.estimation.kalman import chi2_gate, FilterInputError, StaticTargetKF
from activeloc_ros.estimation.pixel_filter import PixelStereoFilter
from activeloc_ros.estimation.sample_belief import SampleBelief
from activeloc_ros.estimation.stereo import StereoModel
from activeloc_ros.estimation.target_belief import FILTER, SEARCH, TargetBelief
from activeloc_ros.mission.model import SensorConfig
from activeloc_ros.persistence import StateError
import numpy as np
import pytest

SENSOR = SensorConfig()
STEREO = StereoModel(SENSOR)
PRIOR = (np.array([0.0, 0.0]), np.array([[60.0, 10.0], [10.0, 40.0]]))
N_SAMPLES = 300
CASES = [('gaussian', 'world'), ('pixel', 'pixel'), ('pixel', 'pixel_iekf'),
         ('gaussian', 'pixel')]


def _belief(mode, estimator, prior=PRIOR, seed=(7, 3, 1), gate=None, dropout=0.1):
    return TargetBelief(prior[0], prior[1], SENSOR, mode, estimator,
                        chi2_gate(0.999) if gate is None else gate, seed=list(seed),
                        n_samples=N_SAMPLES, dropout=dropout)


def _event(rng, belief, truth, mode):
    """
    Return one observation from a random view near the truth, drawn by `rng` alone.

    Mostly views facing the truth from 3-25 m (with heading error: some see nothing); one
    in eight is a picture that misses from 4 m in front of the belief's estimate, which a
    tight filter finds nearly impossible (the search re-opens).
    """
    if rng.random() < 0.125:
        bearing = rng.uniform(0.0, 2.0 * math.pi)
        x = belief.x
        centre = x + 4.0 * np.array([math.cos(bearing), math.sin(bearing)])
        return ('miss', centre, bearing + math.pi)
    r, bearing = rng.uniform(3.0, 25.0), rng.uniform(0.0, 2.0 * math.pi)
    centre = truth + r * np.array([math.cos(bearing), math.sin(bearing)])
    heading = bearing + math.pi + rng.normal(0.0, 0.35)
    meas = STEREO.simulate(truth, centre, heading, rng, mode=mode)
    if meas is None or rng.random() < 0.1:
        return ('miss', centre, heading)
    pose_cov = None
    if rng.random() < 0.5:
        pose_cov = np.diag([0.02, 0.01, 1e-4]) * rng.uniform(0.5, 2.0)
    return ('detect', meas[0], meas[1], centre, heading, pose_cov)


def _apply(belief, event):
    if event[0] == 'miss':
        out = belief.miss(event[1], event[2])
    else:
        try:
            out = belief.detect(*event[1:])
        except FilterInputError as exc:
            return ('refused', str(exc))
    return (out.result, out.reason, out.handed_over, out.reinitialised,
            repr(out.mahalanobis2))


def _fingerprint(belief):
    """Return everything observable of a belief, as bytes and strings (bit-exact)."""
    cloud = belief.cloud()
    return (belief.phase, belief.x.tobytes(), belief.P.tobytes(), belief.n_negative,
            belief.n_reopened,
            None if cloud is None else (cloud[0].tobytes(), cloud[1].tobytes()))


def attributes(obj, depth=0):
    """
    Return every attribute of obj, recursively, in a form that compares bit for bit.

    A restored object must equal the original in all of them: an attribute added to a
    class without adding it to its state() makes this differ.
    """
    if isinstance(obj, np.ndarray):
        return ('array', obj.dtype.str, obj.shape, obj.tobytes())
    if isinstance(obj, np.random.Generator):
        return ('rng', repr(obj.bit_generator.state))
    if isinstance(obj, float):
        return repr(obj)
    if isinstance(obj, (list, tuple)):
        return [attributes(v, depth) for v in obj]
    if isinstance(obj, dict):
        return {k: attributes(v, depth) for k, v in obj.items()}
    if hasattr(obj, '__dict__') and depth < 4:
        return (type(obj).__name__, {k: attributes(v, depth + 1)
                                     for k, v in sorted(vars(obj).items())})
    return repr(obj)


def _run(mode, estimator, seed, steps=44, dropout=0.0, max_copies=8):
    """
    Run one sequence, restoring copies along the way.

    Copies are made at a random step, every 5 steps while searching, and after each change
    of phase.

    Return (phases seen, update outcomes).
    """
    rng = np.random.default_rng(seed)
    truth = PRIOR[0] + np.linalg.cholesky(PRIOR[1]) @ rng.standard_normal(2)
    original = _belief(mode, estimator, dropout=dropout)
    cut = int(rng.integers(0, steps))
    copies, phases, trace, phase = [], set(), [], original.phase
    for step in range(steps):
        searching = original.phase == SEARCH and step % 5 == 0
        if (step == cut or original.phase != phase or searching) and len(copies) < max_copies:
            copied = _belief(mode, estimator, prior=(np.array([5.0, -3.0]), 9.0 * np.eye(2)),
                             dropout=dropout)
            copied.restore(json.loads(json.dumps(original.state())))
            assert _fingerprint(copied) == _fingerprint(original)
            copies.append((step, copied))
        phase = original.phase
        event = _event(rng, original, truth, mode)
        a = _apply(original, event)
        phases.add(original.phase)
        trace.append(a)
        for start, copied in copies:
            b = _apply(copied, event)
            assert b == a, f'step {step} (restored at {start}): {b} != {a}'
            assert _fingerprint(copied) == _fingerprint(original), \
                f'step {step} (restored at {start})'
            assert attributes(copied) == attributes(original), \
                f'step {step} (restored at {start}): an attribute differs'
    for _, copied in copies:
        assert json.dumps(copied.state()) == json.dumps(original.state())
        assert attributes(copied) == attributes(original)
    return phases, trace


@pytest.mark.parametrize('mode,estimator', CASES)
def test_a_restored_belief_continues_bit_for_bit(mode, estimator):
    phases, traces = set(), []
    for seed in range(3):
        # without dropout a miss in front of a tight filter contradicts it (re-opening)
        p, t = _run(mode, estimator, seed, dropout=0.1 if seed == 2 else 0.0)
        phases |= p
        traces += t
    results = {t[0] for t in traces}
    # The sequences must have covered what they are meant to cover.
    assert phases == {SEARCH, FILTER}
    assert {'fused', 'negative'} <= results
    assert any(t[2] for t in traces if len(t) > 2), 'no hand-over happened'
    assert any('re-opened' in t[1] for t in traces if len(t) > 2), 'no search re-opened'


def test_state_round_trips_every_phase_and_the_generator():
    belief = _belief('pixel', 'pixel')
    state = belief.state()
    again = _belief('pixel', 'pixel', prior=(np.ones(2), np.eye(2) * 50.0))
    again.restore(json.loads(json.dumps(state)))
    # The Generator continues where the original's is: the next draws are equal.
    assert again.samples._rng.random() == belief.samples._rng.random()
    assert json.loads(json.dumps(state))['samples']['rng']['bit_generator'] == 'PCG64'


def _tight(mode='gaussian', estimator='world'):
    """Return a belief handed over to its filter (one detection 4 m in front)."""
    belief = _belief(mode, estimator, prior=(np.zeros(2), 1.0 * np.eye(2)))
    assert belief.phase == FILTER
    belief.detect(np.array([0.1, 0.0]), 0.01 * np.eye(2), np.array([-4.0, 0.0]), 0.0)
    return belief


@pytest.mark.parametrize('change,words', [
    (lambda s: s.update(mode='pixel'), ['mode', 'configured']),
    (lambda s: s.update(estimator='pixel'), ['estimator']),
    (lambda s: s.update(gate=1.0), ['gate']),
    (lambda s: s.update(seed=[1, 2, 3]), ['seed']),
    (lambda s: s.update(n_samples=10), ['n_samples']),
    (lambda s: s.update(phase='search'), ['search']),
    (lambda s: s.update(phase='nope'), ['phase', 'nope']),
    (lambda s: s.pop('filter'), ['missing', 'filter']),
    (lambda s: s['filter'].update(x=[1.0, float('nan')]), ['filter.x', 'non-finite']),
    (lambda s: s['filter'].update(x=[1.0]), ['filter.x', 'shape']),
    (lambda s: s['filter'].update(P=[[1.0, 2.0], [2.0, 1.0]]), ['filter.P', 'positive']),
    (lambda s: s['filter'].update(P=[[1.0, 0.5], [0.0, 1.0]]), ['filter.P', 'symmetric']),
    (lambda s: s['filter'].update(n_fused=-1), ['n_fused', 'outside']),
    (lambda s: s['filter'].update(n_fused=1.5), ['n_fused', 'integer']),
    (lambda s: s['filter'].update(consecutive_rejections=9), ['consecutive_rejections']),
    (lambda s: s['filter'].update(type='pixel_filter'), ['type']),
    (lambda s: s.update(n_negative=True), ['n_negative', 'integer']),
    (lambda s: s.update(type='samples'), ['type']),
])
def test_a_bad_filter_state_is_refused_and_changes_nothing(change, words):
    belief = _tight()
    state = json.loads(json.dumps(belief.state()))
    before = _fingerprint(belief)
    change(state)
    target = _tight()
    target.detect(np.array([0.2, 0.1]), 0.01 * np.eye(2), np.array([-4.0, 1.0]), 0.0)
    _assert_refused(target, state, words)
    assert _fingerprint(belief) == before


def _assert_refused(target, state, words):
    """Restoring `state` into target raises StateError naming `words`; target is unchanged."""
    kept = _fingerprint(target)
    with pytest.raises(StateError) as info:
        target.restore(state)
    for word in words:
        assert word in str(info.value), str(info.value)
    assert _fingerprint(target) == kept


def _searching():
    belief = _belief('gaussian', 'world')
    belief.miss(np.array([-30.0, 0.0]), 0.0)
    belief.detect(np.array([1.0, 0.5]), np.diag([0.5, 20.0]), np.array([-25.0, 0.0]), 0.0)
    assert belief.phase == SEARCH
    return belief


def _b64_flip(obj):
    text = obj['base64']
    obj['base64'] = ('A' if text[0] != 'A' else 'B') + text[1:-4] + '!!!='


@pytest.mark.parametrize('change,words', [
    (lambda s: s['samples'].update(n=N_SAMPLES + 1), ['samples.n']),
    (lambda s: s['samples'].update(h=0.5), ['samples.h']),
    (lambda s: s['samples'].update(dropout=0.0), ['dropout']),
    (lambda s: s['samples']['x'].update(shape=[N_SAMPLES - 1, 2]), ['samples.x', 'shape']),
    (lambda s: s['samples']['x'].update(base64=s['samples']['x']['base64'][:-8]),
     ['samples.x', 'bytes']),
    (lambda s: s['samples'].update(x=s['samples']['w']), ['samples.x', 'shape']),
    (lambda s: _b64_flip(s['samples']['w']), ['samples.w', 'base64']),
    (lambda s: s['samples']['x'].update(array='int64'), ['samples.x', 'float64']),
    (lambda s: s['samples'].update(w=s['samples']['w'] | {'base64': _nan_array()}),
     ['samples.w', 'non-finite']),
    (lambda s: s['samples']['rng'].update(bit_generator='MT19937'), ['rng', 'PCG64']),
    (lambda s: s['samples']['rng'].update(state='zz'), ['rng.state', 'hexadecimal']),
    (lambda s: s['samples']['rng'].update(inc='0x2'), ['rng.inc', 'odd']),
    (lambda s: s['samples']['rng'].update(has_uint32=2), ['has_uint32']),
    (lambda s: s['samples']['detections'][0].update(Q=None), ['detections[0]', 'Q']),
    (lambda s: s['samples']['detections'][0].update(heading='x'), ['detections[0].heading']),
    (lambda s: s['samples'].update(log_z=None), ['log_z', 'number']),
    (lambda s: s['samples'].update(miss_headings=s['samples']['w']), ['miss_headings']),
    (lambda s: s['samples'].update(P0=[[1.0, 0.0], [0.0, -1.0]]), ['samples.P0']),
    (lambda s: s.update(filter=s['samples']), ['search', 'nothing else']),
])
def test_a_bad_sample_state_is_refused_and_changes_nothing(change, words):
    state = json.loads(json.dumps(_searching().state()))
    change(state)
    target = _searching()
    target.miss(np.array([0.0, -30.0]), math.pi / 2)
    _assert_refused(target, state, words)


def _nan_array():
    import base64
    return base64.b64encode(np.full(N_SAMPLES, np.nan).tobytes()).decode('ascii')


def test_weights_that_do_not_sum_to_one_are_refused():
    belief = _searching()
    state = json.loads(json.dumps(belief.state()))
    import base64
    state['samples']['w']['base64'] = base64.b64encode(
        np.full(N_SAMPLES, 2.0 / N_SAMPLES).tobytes()).decode('ascii')
    with pytest.raises(StateError, match='sum to 1'):
        _searching().restore(state)


def test_the_filters_round_trip_on_their_own():
    kf = StaticTargetKF([1.0, 2.0], [[2.0, 0.3], [0.3, 1.0]], gate=chi2_gate(0.99))
    kf.update([1.5, 2.5], [[0.5, 0.0], [0.0, 0.5]])
    copy_kf = StaticTargetKF([0.0, 0.0], np.eye(2), gate=chi2_gate(0.99))
    copy_kf.restore(json.loads(json.dumps(kf.state())))
    for f in (kf, copy_kf):
        f.update([1.2, 2.2], [[0.4, 0.1], [0.1, 0.3]])
    assert kf.x.tobytes() == copy_kf.x.tobytes() and kf.P.tobytes() == copy_kf.P.tobytes()
    assert copy_kf.n_fused == 2
    with pytest.raises(StateError, match='gate'):
        StaticTargetKF([0.0, 0.0], np.eye(2)).restore(kf.state())

    pf = PixelStereoFilter([0.0, 10.0], 4.0 * np.eye(2), SENSOR, max_batch=3)
    for k in range(5):  # more than max_batch: the oldest are folded into the prior
        pf.update_point([0.1 * k, 10.0], [0.0, 0.0], math.pi / 2)
    copy_pf = PixelStereoFilter([0.0, 0.0], np.eye(2), SENSOR, max_batch=3)
    copy_pf.restore(json.loads(json.dumps(pf.state())))
    for f in (pf, copy_pf):
        f.update_point([0.3, 9.9], [1.0, 0.0], 2.0)
    assert pf.x.tobytes() == copy_pf.x.tobytes() and pf.P.tobytes() == copy_pf.P.tobytes()
    with pytest.raises(StateError, match='max_batch'):
        PixelStereoFilter([0.0, 0.0], np.eye(2), SENSOR).restore(pf.state())
    bad = copy.deepcopy(pf.state())
    bad['history'][0]['R'] = [[1.0, 0.0]]
    with pytest.raises(StateError, match=r'history\[0\]\.R'):
        copy_pf.restore(bad)


def test_sample_belief_refuses_another_mode():
    samples = SampleBelief(np.zeros(2), 10.0 * np.eye(2), SENSOR, 'gaussian', n_samples=50)
    other = SampleBelief(np.zeros(2), 10.0 * np.eye(2), SENSOR, 'pixel', n_samples=50)
    with pytest.raises(StateError, match='mode'):
        other.restore(samples.state())
