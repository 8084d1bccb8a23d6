"""
Which detection of a picture is which target's: JPDA marginals, or a global nearest neighbour.

Inputs, for T targets in view and D detections of one picture:

* log_ratio (T, D): log [e_ij / kappa_j], e_ij = (1 - dropout) p_i(y_j, visible) the
  density that target i produces detection j there (the part of its belief the picture sees:
  TargetBelief.detection_density), kappa_j the clutter density at y_j; -inf where j is
  outside target i's gate;
* log_miss (T,): log (1 - P_D,i), the probability that the picture shows nothing of target i.

An association event assigns each target at most one detection, each detection at most one
target; the rest are clutter. Its probability is proportional to
prod_{i -> j} e_ij / kappa_j prod_{i missed} (1 - P_D,i) (Poisson clutter: the kappa of the
unassigned detections is common to every event, Bar-Shalom & Fortmann's JPDA).

* :func:`jpda` returns the marginals beta (T, 1 + D): column 0 the probability that target i
  was missed, column 1 + j that detection j is target i's. Exact, by enumerating the events
  of each cluster (targets linked by a shared gated detection); a cluster with more than
  MAX_EVENTS events falls back to :func:`gnn`.
* :func:`gnn` returns the single most probable event (scipy's linear_sum_assignment on the
  costs -log), as 0/1 marginals in the same layout. Where no event is possible (a target
  with P_D = 1 and nothing in its gate) that target is reported missed.
"""

import math
from typing import List, Tuple

import numpy as np
from scipy.optimize import linear_sum_assignment

MAX_EVENTS = 50000
"""Largest cluster (in events, bounded by prod (1 + gated_i)) that jpda enumerates."""

FORBIDDEN = 1e12
"""Cost of an assignment outside the gate (linear_sum_assignment wants finite costs)."""


def _check(log_ratio, log_miss) -> Tuple[np.ndarray, np.ndarray]:
    r = np.asarray(log_ratio, dtype=float)
    m = np.asarray(log_miss, dtype=float)
    if r.ndim != 2 or m.shape != (r.shape[0],):
        raise ValueError(f'log_ratio (T, D) and log_miss (T,) expected, got shapes {r.shape} '
                         f'and {m.shape}')
    if np.any(np.isnan(r)) or np.any(np.isnan(m)) or np.any(r == math.inf) or \
            np.any(m == math.inf):
        raise ValueError('log_ratio and log_miss must not be nan or +inf')
    return r, m


def clusters(gated) -> List[Tuple[List[int], List[int]]]:
    """
    Return the clusters of a gate matrix (T, D) of booleans: [(targets, detections)].

    Targets that share no gated detection, directly or through others, are independent:
    each cluster's events can be enumerated on their own. A target with no gated detection
    is a cluster of its own with no detections.
    """
    gated = np.asarray(gated, dtype=bool)
    n_t, n_d = gated.shape
    parent = list(range(n_t + n_d))

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for i, j in zip(*np.nonzero(gated)):
        parent[find(int(i))] = find(n_t + int(j))
    groups = {}
    for k in range(n_t + n_d):
        groups.setdefault(find(k), []).append(k)
    out = []
    for members in groups.values():
        targets = [k for k in members if k < n_t]
        if targets:
            out.append((targets, [k - n_t for k in members if k >= n_t]))
    return sorted(out)


def event_count(gated) -> int:
    """Return an upper bound of the events of a gate matrix: prod_i (1 + gated_i)."""
    return int(np.prod([1 + int(n) for n in np.sum(np.asarray(gated, dtype=bool), axis=1)],
                       dtype=float))


def gnn(log_ratio, log_miss) -> np.ndarray:
    """
    Return the most probable event as 0/1 marginals beta (T, 1 + D) (module docstring).

    linear_sum_assignment on the (T, D + T) costs: -log_ratio for a detection inside the
    gate, -log_miss on target i's own miss column, FORBIDDEN elsewhere.
    """
    r, m = _check(log_ratio, log_miss)
    n_t, n_d = r.shape
    beta = np.zeros((n_t, 1 + n_d))
    if n_t == 0:
        return beta
    cost = np.full((n_t, n_d + n_t), FORBIDDEN)
    cost[:, :n_d] = np.where(np.isfinite(r), -r, FORBIDDEN)
    cost[np.arange(n_t), n_d + np.arange(n_t)] = np.where(np.isfinite(m), -m, FORBIDDEN)
    rows, cols = linear_sum_assignment(cost)
    for i, c in zip(rows, cols):
        # A forbidden cost is no assignment: a target surely detected (P_D = 1) with no
        # detection in its gate is reported missed, which says its belief was wrong.
        beta[i, 1 + c if c < n_d and cost[i, c] < FORBIDDEN else 0] = 1.0
    return beta


def _enumerate(r: np.ndarray, m: np.ndarray, targets, detections) -> np.ndarray:
    """Return the marginals (len(targets), 1 + len(detections)) of one cluster, exactly."""
    sub_r = r[np.ix_(targets, detections)]
    sub_m = m[targets]
    n_t, n_d = sub_r.shape
    options = [[-1] + [j for j in range(n_d) if np.isfinite(sub_r[i, j])] for i in range(n_t)]
    events, logs = [], []

    def walk(i, used, chosen, log_p):
        if i == n_t:
            events.append(tuple(chosen))
            logs.append(log_p)
            return
        for j in options[i]:
            if j >= 0 and j in used:
                continue
            term = sub_m[i] if j < 0 else sub_r[i, j]
            if term == -math.inf:
                continue
            chosen.append(j)
            if j >= 0:
                used.add(j)
            walk(i + 1, used, chosen, log_p + term)
            chosen.pop()
            if j >= 0:
                used.discard(j)

    walk(0, set(), [], 0.0)
    beta = np.zeros((n_t, 1 + n_d))
    if not events:  # every target surely detected and fewer detections: the best guess
        return gnn(sub_r, sub_m)
    logs = np.array(logs)
    p = np.exp(logs - np.max(logs))
    p /= p.sum()
    for prob, event in zip(p, events):
        for i, j in enumerate(event):
            beta[i, 1 + j] += prob  # j = -1 lands in column 0, the miss
    return beta


def jpda(log_ratio, log_miss) -> Tuple[np.ndarray, int]:
    """
    Return (beta (T, 1 + D), clusters that fell back to gnn) of the JPDA marginals.

    Each cluster's events are enumerated (module docstring) unless there are more than
    MAX_EVENTS of them; then that cluster gets :func:`gnn`'s 0/1 marginals.
    """
    r, m = _check(log_ratio, log_miss)
    n_t, n_d = r.shape
    beta = np.zeros((n_t, 1 + n_d))
    fallbacks = 0
    for targets, dets in clusters(np.isfinite(r)):
        sub = r[np.ix_(targets, dets)]
        if event_count(np.isfinite(sub)) > MAX_EVENTS:
            part = gnn(sub, m[targets])
            fallbacks += 1
        else:
            part = _enumerate(r, m, targets, dets)
        cols = [0] + [1 + j for j in dets]
        beta[np.ix_(targets, cols)] = part
    return beta, fallbacks
