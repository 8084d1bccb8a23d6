"""Truth modes of the benchmarks: full prior, truncated at 1.5 sigma, exactly K sigma away."""

import hashlib
import math
import re

from activeloc_ros.direct_loop import draw_truths, mission_truths
from activeloc_ros.mission.config import load_mission
from activeloc_ros.mission.scenarios import draw_true_positions, parse_truths, TruthMode
import numpy as np
import pytest

# sha256 of draw_truths(mission, s) for hex10 then paper_single, s = 0..19, as drawn before
# the truth modes existed: mode truncated must keep drawing exactly these.
TRUNCATED_SHA256 = '03bde6a45f468f07e34fd82f960d1f68910871c44e06cbb8bca820f1e265a445'

MEANS = [[0.0, 0.0], [100.0, -50.0], [-20.0, 30.0]]
COVS = [[[100.0, 0.0], [0.0, 100.0]], [[225.0, 40.0], [40.0, 9.0]], [[16.0, -5.0], [-5.0, 30.0]]]


def _mahalanobis(points, means=MEANS, covs=COVS):
    return np.array([math.sqrt(d @ np.linalg.solve(c, d)) for d, c in
                     zip(np.asarray(points) - np.asarray(means), np.asarray(covs))])


@pytest.mark.parametrize('text, expected', [
    ('full', TruthMode('full')), ('truncated', TruthMode('truncated')),
    ('offset:2', TruthMode('offset', 2.0)), ('offset:0', TruthMode('offset', 0.0)),
    ('offset:1.25', TruthMode('offset', 1.25)), ('offset:3e0', TruthMode('offset', 3.0)),
])
def test_parse_truths_reads_the_three_modes(text, expected):
    assert parse_truths(text) == expected
    assert parse_truths(str(expected)) == expected
    assert parse_truths(expected) == expected


def test_the_label_of_a_mode_is_its_shortest_exact_text():
    assert str(parse_truths('offset:2.0')) == 'offset:2'
    assert str(parse_truths('offset:0.1234567891')) == 'offset:0.1234567891'


@pytest.mark.parametrize('text', [
    'Full', 'truncated:2', 'offset', 'offset:', 'offset:x', 'offset:-1', 'offset:nan',
    'offset:inf', '', None, 2.0, TruthMode('offset', None), TruthMode('full', 1.0),
])
def test_parse_truths_names_what_it_rejects(text):
    with pytest.raises(ValueError, match=re.escape(repr(text))):
        parse_truths(text)


def test_truncated_draws_are_todays_draws():
    digest = hashlib.sha256()
    for name in ('hex10', 'paper_single'):
        mission = load_mission(name)
        for seed in range(20):
            drawn = draw_truths(mission, seed, mode='truncated')
            np.testing.assert_array_equal(drawn, draw_truths(mission, seed))
            digest.update(drawn.tobytes())
    assert digest.hexdigest() == TRUNCATED_SHA256
    hex10 = load_mission('hex10')
    np.testing.assert_array_equal(draw_truths(hex10, 0, mode='truncated'), mission_truths(hex10))


def test_full_draws_are_the_untruncated_draws_of_the_same_stream():
    drawn = np.array([draw_true_positions(MEANS, COVS, s, mode='full') for s in range(200)])
    for seed in (0, 7):
        np.testing.assert_array_equal(
            drawn[seed], draw_true_positions(MEANS, COVS, seed, max_sigma=math.inf))
    # Mahalanobis distances of N(0, I_2) draws: about 32 % beyond 1.5 sigma.
    distances = np.concatenate([_mahalanobis(d) for d in drawn])
    assert 0.25 < np.mean(distances > 1.5) < 0.40
    assert distances.max() > 2.5


@pytest.mark.parametrize('k', [0.0, 1.0, 2.5])
def test_offset_draws_are_exactly_k_sigma_away_at_seeded_bearings(k):
    drawn = [draw_true_positions(MEANS, COVS, s, mode=f'offset:{k}') for s in range(20)]
    for points in drawn:
        np.testing.assert_allclose(_mahalanobis(points), k, atol=1e-6)
    np.testing.assert_array_equal(drawn[3], draw_true_positions(MEANS, COVS, 3,
                                                                mode=TruthMode('offset', k)))
    if k > 0:
        # Whitened bearings differ between targets and seeds.
        white = [np.linalg.solve(np.linalg.cholesky(c), p - m) for points in drawn
                 for p, m, c in zip(points, np.asarray(MEANS), np.asarray(COVS))]
        bearings = np.mod([math.atan2(w[1], w[0]) for w in white], 2 * math.pi)
        assert len(np.unique(bearings)) == len(bearings) and np.std(bearings) > 1.0
        assert bearings.max() - bearings.min() > math.pi


def test_draws_are_rounded_and_deterministic():
    for mode in ('full', 'truncated', 'offset:2'):
        a = draw_true_positions(MEANS, COVS, 5, mode=mode)
        np.testing.assert_array_equal(a, draw_true_positions(MEANS, COVS, 5, mode=mode))
        np.testing.assert_array_equal(a, np.round(a, 6))
        assert not np.array_equal(a, draw_true_positions(MEANS, COVS, 6, mode=mode))


def test_max_sigma_belongs_to_truncated_only():
    mission = load_mission('paper_single')
    wide = draw_truths(mission, 3, 2.5, mode='truncated')
    np.testing.assert_array_equal(wide, draw_truths(mission, 3, max_sigma=2.5))
    for mode in ('full', 'offset:1'):
        with pytest.raises(ValueError, match='max_sigma=2.5'):
            draw_truths(mission, 3, 2.5, mode=mode)
    for bad in (0.0, -1.0, math.nan):
        with pytest.raises(ValueError, match='max_sigma'):
            draw_true_positions(MEANS, COVS, 0, max_sigma=bad)
    with pytest.raises(ValueError, match="'sideways'"):
        draw_truths(mission, 3, mode='sideways')
