"""
Direct (ROS-free) mission loop: planner, kinematic robot, stereo sensor, Kalman filters.

It runs exactly the cycle the four nodes run over DDS (goal -> drive -> observe ->
measurement -> estimate -> next decision) in one Python loop, so benchmarks over many
seeds are fast. Random streams: one numpy Generator per target, seeded from
(seed, target index), so a target's n-th measurement draws the same noise whatever the
planner does elsewhere; truths are the mission's or drawn by the caller.
"""

from dataclasses import dataclass, field
import math
import time
from typing import Callable, List, Optional, Union

from activeloc_ros.estimation.kalman import chi2_gate, FilterInputError
from activeloc_ros.estimation.stereo import StereoModel
from activeloc_ros.estimation.target_belief import belief_seed, TargetBelief
from activeloc_ros.mission.model import Mission
from activeloc_ros.mission.scenarios import draw_true_positions, TruthMode
from activeloc_ros.planners.base import CLOSED, FAILED, OPEN, Planner
from activeloc_ros.planners.search import SearchPlanner
import numpy as np


def noise_streams(seed: int, n: int) -> List[np.random.Generator]:
    """Return one independent Generator per target, derived from (seed, index)."""
    return [np.random.default_rng([int(seed), i]) for i in range(n)]


def dropout_stream(seed: int) -> np.random.Generator:
    """Return the Generator of sensor dropout draws (one draw per observation)."""
    return np.random.default_rng([int(seed), 1 << 30])


def draw_truths(mission: Mission, seed: int, max_sigma: float = 1.5, *,
                mode: Union[str, TruthMode] = 'truncated') -> np.ndarray:
    """
    Return truths (M, 2) drawn from the mission's priors in the truth `mode`.

    The default, ``truncated``, draws within `max_sigma` as the presets' were; ``full``
    draws from the whole prior and ``offset:K`` exactly K sigma from the mean (see
    :func:`activeloc_ros.mission.scenarios.draw_true_positions`).
    """
    return draw_true_positions([t.prior_mean for t in mission.targets],
                               [t.prior_cov for t in mission.targets], seed, max_sigma,
                               mode=mode)


def mission_truths(mission: Mission) -> np.ndarray:
    """Return the true positions (M, 2); a target without one uses its prior mean."""
    return np.array([t.true_position if t.true_position is not None else t.prior_mean
                     for t in mission.targets], dtype=float)


@dataclass
class TargetResult:
    """Final state of one target."""

    name: str
    true_position: List[float]
    final_estimate: List[float]
    covariance: List[List[float]]
    error_m: float
    nees: float
    trace: float
    measurements: int
    misses: int
    status: str
    reason: str = ''


@dataclass
class MissionResult:
    """Outcome of one mission run (the fields of summary.json)."""

    planner: str
    noise: str
    seed: int
    targets: List[TargetResult]
    distance_m: float
    steps: int
    objective_H: float
    completed: bool
    done_reason: str
    wall_seconds: float
    path: List[List[float]] = field(default_factory=list)
    decision_seconds: List[float] = field(default_factory=list)
    search_decisions: List[bool] = field(default_factory=list)


def target_status(log, n_measurements: int) -> str:
    """Report a target as localized only if it was measured and not given up on."""
    if log.status == FAILED:
        return 'failed'
    if n_measurements == 0:
        return 'unobserved'
    return 'localized'


def summarize(mission: Mission, planner: Planner, filters, truths, path, distance, steps,
              noise, seed, wall, latencies, completed) -> MissionResult:
    """Build the MissionResult from the final filters and the planner's logs."""
    rho = mission.planner.rho
    results = []
    for i, (t, kf) in enumerate(zip(mission.targets, filters)):
        err = kf.x - truths[i]
        results.append(TargetResult(
            name=t.name, true_position=truths[i].tolist(), final_estimate=kf.x.tolist(),
            covariance=kf.P.tolist(), error_m=float(np.linalg.norm(err)),
            nees=float(err @ np.linalg.solve(kf.P, err)), trace=float(np.trace(kf.P)),
            measurements=planner.targets[i].measurements, misses=planner.targets[i].misses,
            status=target_status(planner.targets[i], planner.targets[i].measurements),
            reason=planner.targets[i].reason))
    objective = (1.0 - rho) * sum(math.sqrt(r.trace) for r in results) + rho * distance
    return MissionResult(
        planner=planner.name, noise=noise, seed=int(seed), targets=results,
        distance_m=float(distance), steps=int(steps), objective_H=float(objective),
        completed=bool(completed), done_reason=planner.done_reason, wall_seconds=wall,
        path=[list(map(float, p)) for p in path], decision_seconds=latencies)


def run_mission(mission: Mission, planner: Planner, seed: int = 0, noise: str = 'gaussian',
                truths: Optional[np.ndarray] = None, max_steps: int = 10000,
                gate_probability: Optional[float] = 0.999, dropout: float = 0.0,
                on_step: Optional[Callable[[int], None]] = None,
                estimator: str = 'world') -> MissionResult:
    """
    Run one mission to completion with the direct loop.

    Mirrors the nodes' defaults: the kf node's 99.9 % chi-square gate, and the sensor's
    draw order (one dropout number per observation, then the target's noise stream). Each
    target's belief is a :class:`~activeloc_ros.estimation.target_belief.TargetBelief`: a
    sample set fed every miss and detection until it is tight, then the estimator's filter;
    the planner gets the sample sets and, unless it has one, a search planner.

    :param truths: (M, 2) true target positions; default: the mission's.
    :param gate_probability: chi-square gate of the filters, or None to fuse everything.
    :param dropout: probability that a visible target yields no measurement.
    :param estimator: 'world' (StaticTargetKF on (y, Q)) or a pixel-space estimator of
        :data:`activeloc_ros.estimation.pixel_filter.ESTIMATORS` ('pixel', ...), fed the pixels
        recovered from the triangulated point and the rig pose.
    """
    t0 = time.perf_counter()
    truths = mission_truths(mission) if truths is None else np.asarray(truths, dtype=float)
    stereo = StereoModel(mission.sensor)
    rngs = noise_streams(seed, mission.n_targets)
    drop_rng = dropout_stream(seed)
    gate = None if gate_probability is None else chi2_gate(gate_probability)
    filters = [TargetBelief(t.prior_mean, t.prior_cov, mission.sensor, noise, estimator, gate,
                            seed=belief_seed(seed, i), dropout=dropout)
               for i, t in enumerate(mission.targets)]
    if planner.search is None:
        planner.search = SearchPlanner(mission, noise, dropout)
    position = np.array(mission.robot.start, dtype=float)
    path = [position.copy()]
    distance, steps, latencies, searches = 0.0, 0, [], []
    completed = False
    for _ in range(max_steps):
        estimates = [(kf.x, kf.P) for kf in filters]
        clouds = [kf.cloud() for kf in filters]
        tic = time.perf_counter()
        action = planner.next_action(position, estimates, clouds)
        latencies.append(time.perf_counter() - tic)
        searches.append(action is not None and action.search)
        if action is None:
            completed = True
            break
        distance += float(np.linalg.norm(action.position - position))
        position = np.array(action.position, dtype=float)
        path.append(position.copy())
        steps += 1
        i = action.target
        dropped = drop_rng.random() < dropout
        meas = None if dropped and stereo.visible(truths[i], position, action.heading) else \
            stereo.simulate(truths[i], position, action.heading, rngs[i], mode=noise)
        fused = False
        if meas is None:
            filters[i].miss(position, action.heading)  # a miss is a measurement too
        else:
            try:
                fused = filters[i].detect(meas[0], meas[1], position, action.heading).accepted
            except FilterInputError:
                fused = False
        planner.report(fused)
        if on_step is not None:
            on_step(steps)
    result = summarize(mission, planner, filters, truths, path, distance, steps, noise, seed,
                       time.perf_counter() - t0, latencies, completed)
    result.search_decisions = searches
    return result


__all__ = ['CLOSED', 'FAILED', 'OPEN', 'MissionResult', 'TargetResult', 'draw_truths',
           'dropout_stream', 'mission_truths', 'noise_streams', 'run_mission']
