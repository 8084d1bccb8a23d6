"""JPDA marginals and the global nearest neighbour against brute-force enumeration."""

import itertools
import math

from activeloc_ros.perception.association import (
    clusters, event_count, gnn, jpda, MAX_EVENTS,
)
import numpy as np
import pytest


def brute_events(log_ratio, log_miss):
    """Yield (assignment tuple (-1 = missed), log weight) of every feasible event."""
    n_t, n_d = log_ratio.shape
    for event in itertools.product(range(-1, n_d), repeat=n_t):
        used = [j for j in event if j >= 0]
        if len(used) != len(set(used)):
            continue
        log_w = sum(log_miss[i] if j < 0 else log_ratio[i, j] for i, j in enumerate(event))
        if log_w > -math.inf:
            yield event, log_w


def brute_marginals(log_ratio, log_miss):
    n_t, n_d = log_ratio.shape
    events = list(brute_events(log_ratio, log_miss))
    top = max(w for _, w in events)
    total = sum(math.exp(w - top) for _, w in events)
    beta = np.zeros((n_t, 1 + n_d))
    for event, w in events:
        for i, j in enumerate(event):
            beta[i, 1 + j] += math.exp(w - top) / total
    return beta, max(events, key=lambda e: e[1])[0]


def random_problem(rng, n_t, n_d, p_gate=0.7):
    log_ratio = rng.normal(0.0, 2.0, (n_t, n_d))
    log_ratio[rng.random((n_t, n_d)) > p_gate] = -math.inf
    log_miss = np.log(rng.uniform(0.05, 0.95, n_t))
    return log_ratio, log_miss


@pytest.mark.parametrize('seed', range(40))
def test_jpda_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    log_ratio, log_miss = random_problem(rng, int(rng.integers(1, 4)), int(rng.integers(0, 5)))
    beta, fallbacks = jpda(log_ratio, log_miss)
    want, _ = brute_marginals(log_ratio, log_miss)
    assert fallbacks == 0
    np.testing.assert_allclose(beta, want, atol=1e-12)
    np.testing.assert_allclose(beta.sum(axis=1), 1.0)
    assert np.all(beta[:, 1:].sum(axis=0) <= 1.0 + 1e-12)  # a detection is one target's


@pytest.mark.parametrize('seed', range(40))
def test_gnn_is_the_most_probable_event(seed):
    rng = np.random.default_rng(100 + seed)
    log_ratio, log_miss = random_problem(rng, int(rng.integers(1, 4)), int(rng.integers(0, 5)))
    _, best = brute_marginals(log_ratio, log_miss)
    beta = gnn(log_ratio, log_miss)
    want = np.zeros_like(beta)
    for i, j in enumerate(best):
        want[i, 1 + j] = 1.0
    np.testing.assert_array_equal(beta, want)


def test_clusters_split_independent_targets():
    gated = np.array([[1, 0, 0], [1, 1, 0], [0, 0, 0], [0, 0, 1]], dtype=bool)
    assert clusters(gated) == [([0, 1], [0, 1]), ([2], []), ([3], [2])]
    assert event_count(gated) == 2 * 3 * 1 * 2


def test_a_cluster_too_large_falls_back_to_gnn():
    rng = np.random.default_rng(7)
    log_ratio = rng.normal(0.0, 1.0, (6, 8))  # every pair gated: > MAX_EVENTS events
    log_miss = np.log(np.full(6, 0.3))
    assert event_count(np.isfinite(log_ratio)) > MAX_EVENTS
    beta, fallbacks = jpda(log_ratio, log_miss)
    assert fallbacks == 1
    np.testing.assert_array_equal(beta, gnn(log_ratio, log_miss))


def test_a_surely_detected_target_takes_a_detection():
    # P_D = 1: the miss is impossible, so the one gated detection is the target's.
    beta, _ = jpda(np.array([[-3.0, -math.inf]]), np.array([-math.inf]))
    np.testing.assert_array_equal(beta, [[0.0, 1.0, 0.0]])


@pytest.mark.parametrize('log_ratio, log_miss', [
    (np.zeros(3), np.zeros(3)), (np.zeros((2, 2)), np.zeros(3)),
    (np.array([[np.nan]]), np.zeros(1)), (np.array([[math.inf]]), np.zeros(1)),
])
def test_bad_inputs_are_refused(log_ratio, log_miss):
    with pytest.raises(ValueError):
        jpda(log_ratio, log_miss)
    with pytest.raises(ValueError):
        gnn(log_ratio, log_miss)


def test_a_surely_detected_target_with_nothing_in_its_gate_is_missed():
    # No event is possible (P_D = 1, no gated detection): the honest report is the miss.
    log_ratio = np.array([[-math.inf, -math.inf]])
    for beta in (gnn(log_ratio, np.array([-math.inf])),
                 jpda(log_ratio, np.array([-math.inf]))[0]):
        np.testing.assert_array_equal(beta, [[1.0, 0.0, 0.0]])
