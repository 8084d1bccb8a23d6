"""
Direct (ROS-free) mission loop: planner, kinematic robot, stereo sensor, Kalman filters.

It runs exactly the cycle the four nodes run over DDS (goal -> drive -> observe ->
measurement -> estimate -> next decision) in one Python loop, so benchmarks over many
seeds are fast. Random streams: one numpy Generator per target, seeded from
(seed, target index), so a target's n-th measurement draws the same noise whatever the
planner does elsewhere; truths are the mission's or drawn by the caller.

Pose noise (optional, :class:`PoseNoise`): the robot reaches each commanded view exactly
(the TRUE rig pose, from which the picture is taken: visibility, dropout, pixels), while the
filters are given the BELIEVED pose, truth + bias + white noise, as the nodes are
(``sim/true_pose`` against ``robot_pose``): the measured point is expressed in the world
with the believed pose, a miss is fused at it, and each detection carries the pose
covariance the filters are told (default: the white noise's). The bias is constant over a
mission; both come from streams of their own (:func:`pose_noise_streams`), so the other
streams draw exactly what they draw without pose noise.
"""

from dataclasses import dataclass, field
import math
import time
from typing import Callable, List, Optional, Sequence, Tuple, Union

from activeloc_ros.estimation.kalman import chi2_gate, FilterInputError
from activeloc_ros.estimation.stereo import StereoModel
from activeloc_ros.estimation.target_belief import belief_seed, FILTER, TargetBelief
from activeloc_ros.mission.model import Mission
from activeloc_ros.mission.scenarios import draw_true_positions, TruthMode
from activeloc_ros.perception.camera_sim import clutter_stream, in_sight, simulate_picture
from activeloc_ros.perception.frontend import prior_log_density, StereoFrontEnd
from activeloc_ros.planners.base import CLOSED, FAILED, OPEN, Planner
from activeloc_ros.planners.search import SearchPlanner
from activeloc_ros.world.world import World
import numpy as np


DETECTION_MODES = ('requested', 'all')


def noise_streams(seed: int, n: int) -> List[np.random.Generator]:
    """Return one independent Generator per target, derived from (seed, index)."""
    return [np.random.default_rng([int(seed), i]) for i in range(n)]


def dropout_stream(seed: int) -> np.random.Generator:
    """Return the Generator of sensor dropout draws (one draw per observation)."""
    return np.random.default_rng([int(seed), 1 << 30])


def pose_noise_streams(seed: int) -> Tuple[np.random.Generator, np.random.Generator]:
    """Return the Generators of (white pose noise: 3 normals per picture, the bias: 3 once)."""
    return (np.random.default_rng([int(seed), (1 << 30) + 1]),
            np.random.default_rng([int(seed), (1 << 30) + 2]))


def _three(name: str, value) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f'{name} must be 3 finite numbers [x, y, yaw], got {value!r}')
    return arr


@dataclass(frozen=True)
class PoseNoise:
    """
    Rig pose noise of a direct-loop mission: believed = true + bias + white, over (x, y, yaw).

    :param white_stddev: [sigma_x m, sigma_y m, sigma_yaw rad] of independent noise drawn
        for every picture.
    :param bias_stddev: standard deviations of the constant per-mission bias, drawn once
        per mission from its own stream (ignored when `bias` is given).
    :param bias: the bias [x, y, yaw] itself (world-frame x, y), instead of a draw.
    :param told_cov: pose covariance (3, 3) the filters are told with every detection;
        None: diag(white_stddev^2), the white noise matched. Zeros: told nothing (the pose
        taken as exact).
    """

    white_stddev: Sequence[float] = (0.0, 0.0, 0.0)
    bias_stddev: Sequence[float] = (0.0, 0.0, 0.0)
    bias: Optional[Sequence[float]] = None
    told_cov: Optional[Sequence[Sequence[float]]] = None

    def __post_init__(self):
        for name in ('white_stddev', 'bias_stddev'):
            value = _three(name, getattr(self, name))
            if np.any(value < 0.0):
                raise ValueError(f'{name} must be >= 0, got {value.tolist()}')
        if self.bias is not None:
            _three('bias', self.bias)
        if self.told_cov is not None:
            from activeloc_ros.estimation.rig_pose import check_pose_cov
            check_pose_cov(self.told_cov)

    def told(self) -> Optional[np.ndarray]:
        """Return the pose covariance (3, 3) the filters are told, None if it is zero."""
        cov = np.diag(_three('white_stddev', self.white_stddev) ** 2) \
            if self.told_cov is None else np.asarray(self.told_cov, dtype=float)
        return cov if np.any(cov) else None

    def mission_bias(self, rng: np.random.Generator) -> np.ndarray:
        """Return the mission's bias (3,): the given one, or 3 normals of `rng` scaled."""
        if self.bias is not None:
            return _three('bias', self.bias)
        return rng.standard_normal(3) * _three('bias_stddev', self.bias_stddev)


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


CALIBRATION_BINS = 10

WRONG_KINDS = ('took_clutter', 'took_other_object', 'left_to_clutter', 'left_to_search',
               'left_to_named_search')
"""The kinds of wrong hard decisions against the followed objects (DetectionCounts)."""


@dataclass
class DetectionCounts:
    """
    How the front end labelled the detections of a mission (``detections='all'``).

    targets: true detections; clutter: false ones; swapped: a target's detection labelled
    as another target's; lost: a target's detection labelled clutter (or invalid); false:
    clutter labelled as a target's. Mis-associated = swapped + lost + false. The ``tight_``
    counts are those of the detections the front end fused as hard decisions: of a target
    whose belief was tight (a filter) before the picture (true detections: the true
    target's; clutter: the target it was labelled with, if tight). A searching belief takes
    the association's probabilities instead (a mixture), so its labels commit nothing.
    calibration_n / calibration_hits (CALIBRATION_BINS,): the association probabilities
    beta_ij of every (target in view, detection) pair by tenth, and how often the detection
    was that target's.

    The ``tracked_`` counts score the hard decisions against what each filter followed at
    the time (the object nearest its estimate before the picture) instead of the names: a
    filter that took a detection of the object it followed was right, whatever that object
    is called at the end; clutter a filter took, another object's detection, and a followed
    object's detection left to clutter or to another target were wrong. With no appearance,
    names in close layouts are the priors' guess (README, "Evidence"); these counts are the
    association's own errors, the renames apart (as multi-object tracking scores
    mismatches apart from identity switches).

    ``tracked_kinds`` splits the wrong ones by WRONG_KINDS: a filter took clutter, or another
    object's detection; a followed object's detection was left to clutter, or taken by a
    searching target, whose prior names the object less well than the follower's does
    (``left_to_search``) or better (``left_to_named_search``: the follower holds the
    search's object by rule 6's naming, so the detection went to the target the object is
    called after, and rule 6 re-opens the follower once the search is tight).
    """

    pictures: int = 0
    fallbacks: int = 0
    calibration_n: List[int] = field(default_factory=lambda: [0] * CALIBRATION_BINS)
    calibration_hits: List[int] = field(default_factory=lambda: [0] * CALIBRATION_BINS)
    records: List[Tuple[int, int, bool]] = field(default_factory=list)
    """Every detection as (true label, front end label, hard decision): the counts below."""
    final: List[int] = field(default_factory=list)
    """Every detection's label under the mission's final beliefs (StereoFrontEnd.labels), in
    the order of records: the association a smoother gives it with all the evidence."""
    tracked: List[Tuple[bool, bool]] = field(default_factory=list)
    """Every detection as (hard decision, wrong) against the objects the filters followed
    at the time, in the order of records."""
    tracked_kinds: dict = field(default_factory=lambda: dict.fromkeys(WRONG_KINDS, 0))
    """The wrong ones of them by kind (WRONG_KINDS)."""

    def _columns(self):
        """Return (truth, label, hard, truth is a target, label is wrong) arrays (N,)."""
        rec = np.array(self.records, dtype=int).reshape(-1, 3)
        truth, got, hard = rec[:, 0], rec[:, 1], rec[:, 2].astype(bool)
        true_det = truth >= 0
        wrong = np.where(true_det, got != truth, got >= 0)
        return truth, got, hard, true_det, wrong

    @property
    def targets(self) -> int:
        """Return the number of true detections."""
        return int(np.sum(self._columns()[3]))

    @property
    def clutter(self) -> int:
        """Return the number of false detections."""
        return len(self.records) - self.targets

    @property
    def swapped(self) -> int:
        """Return the true detections labelled as another target's."""
        truth, got, _, true_det, _ = self._columns()
        return int(np.sum(true_det & (got >= 0) & (got != truth)))

    @property
    def lost(self) -> int:
        """Return the true detections labelled clutter (or invalid)."""
        _, got, _, true_det, _ = self._columns()
        return int(np.sum(true_det & (got < 0)))

    @property
    def false(self) -> int:
        """Return the false detections labelled as a target's."""
        _, got, _, true_det, _ = self._columns()
        return int(np.sum(~true_det & (got >= 0)))

    @property
    def tight_targets(self) -> int:
        """Return the true detections decided on by a tight belief."""
        _, _, hard, true_det, _ = self._columns()
        return int(np.sum(hard & true_det))

    @property
    def tight_clutter(self) -> int:
        """Return the false detections a tight belief took."""
        _, _, hard, true_det, _ = self._columns()
        return int(np.sum(hard & ~true_det))

    @property
    def tight_wrong(self) -> int:
        """Return the hard decisions that were wrong."""
        _, _, hard, _, wrong = self._columns()
        return int(np.sum(hard & wrong))

    @property
    def total(self) -> int:
        """Return the number of detections."""
        return len(self.records)

    @property
    def mis_associated(self) -> int:
        """Return swapped + lost + false."""
        return int(np.sum(self._columns()[4]))

    @property
    def final_wrong(self) -> int:
        """Return the detections whose label under the final beliefs is wrong."""
        truth = self._columns()[0]
        final = np.asarray(self.final, dtype=int)
        if len(final) != len(truth):
            raise ValueError(f'{len(final)} final labels for {len(truth)} detections')
        return int(np.sum(np.where(truth >= 0, final != truth, final >= 0)))

    @property
    def tracked_hard(self) -> int:
        """Return the hard decisions scored against the objects followed at the time."""
        return sum(hard for hard, _ in self.tracked)

    @property
    def tracked_wrong(self) -> int:
        """Return those of them that were wrong."""
        return sum(hard and wrong for hard, wrong in self.tracked)

    def add(self, truth_labels, report, tight, follows=None, names=None) -> None:
        """
        Count one picture: its true labels (N,) against the front end's PictureReport.

        :param tight: per target, whether its belief was tight before the picture.
        :param follows: per target, the object (truth index) its filter followed before the
            picture, -1 while searching; None: the ``tracked_`` counts are not kept.
        :param names: (T, T) booleans, names[i, k]: target i's prior makes filter k's
            estimate likelier than k's own prior does (before the picture; None: never).
        """
        truth, got = np.asarray(truth_labels), np.asarray(report.labels)
        self.pictures += 1
        # a hard decision: the true target's belief was tight; clutter: the labelled one's
        self.records += [(int(t), int(g), bool(tight[t]) if t >= 0 else
                          (g >= 0 and bool(tight[g]))) for t, g in zip(truth, got)]
        if follows is not None:
            for t, g in zip(truth, got):
                followers = [k for k, o in enumerate(follows) if t >= 0 and o == t]
                if g >= 0 and follows[g] >= 0:  # a filter took it
                    self.tracked.append((True, follows[g] != t))
                    kind = 'took_clutter' if t < 0 else 'took_other_object'
                else:  # left to clutter or to a search: wrong if a filter followed it
                    self.tracked.append((bool(followers), bool(followers)))
                    kind = 'left_to_clutter' if g < 0 else 'left_to_named_search' if \
                        names is not None and all(names[g, k] for k in followers) else \
                        'left_to_search'
                if self.tracked[-1][1]:
                    self.tracked_kinds[kind] += 1
        self.fallbacks += int(report.fallbacks)
        for outcome in report.targets:
            for j, beta in outcome.betas.items():
                k = min(int(beta * CALIBRATION_BINS), CALIBRATION_BINS - 1)
                self.calibration_n[k] += 1
                self.calibration_hits[k] += int(truth[j] == outcome.index)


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
    prepare_seconds: List[float] = field(default_factory=list)
    """Per goal driven to, the time Planner.prepare took (while driving, not deciding)."""
    detections: Optional[DetectionCounts] = None
    pictures: List[List[float]] = field(default_factory=list)
    """Every picture as [x, y, heading, target asked for, 1 if it measured that target] of
    the true rig (measured: detected, fused or not)."""
    unreachable: int = 0
    """Goals the robot could not reach (no path on the map): no picture was taken."""


def target_status(log, n_measurements: int) -> str:
    """Report a target as localized only if it was measured and not given up on."""
    if log.status == FAILED:
        return 'failed'
    if n_measurements == 0:
        return 'unobserved'
    return 'localized'


def summarize(mission: Mission, planner: Planner, filters, truths, path, distance, steps,
              noise, seed, wall, latencies, completed, measured=None) -> MissionResult:
    """
    Build the MissionResult from the final filters and the planner's logs.

    :param measured: per target the pictures that measured it, when pictures report every
        target in view; None: the planner's count (a picture measures its target only).
    """
    rho = mission.planner.rho
    results = []
    for i, (t, kf) in enumerate(zip(mission.targets, filters)):
        err = kf.x - truths[i]
        n_meas = planner.targets[i].measurements if measured is None else int(measured[i])
        results.append(TargetResult(
            name=t.name, true_position=truths[i].tolist(), final_estimate=kf.x.tolist(),
            covariance=kf.P.tolist(), error_m=float(np.linalg.norm(err)),
            nees=float(err @ np.linalg.solve(kf.P, err)), trace=float(np.trace(kf.P)),
            measurements=n_meas, misses=planner.targets[i].misses,
            status=target_status(planner.targets[i], n_meas),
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
                estimator: str = 'world',
                pose_noise: Optional[PoseNoise] = None, *, detections: str = 'requested',
                clutter_rate: float = 0.0, association: str = 'jpda',
                world: Union[World, None, str] = 'mission') -> MissionResult:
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
    :param pose_noise: rig pose noise (module docstring); None: exact poses.
    :param detections: 'requested' (the picture measures the planner's target only, or
        misses it) or 'all' (a camera: every visible target and clutter, through the
        stereo front end, :mod:`activeloc_ros.perception`).
    :param clutter_rate: 'all': mean false detections per picture, simulated and assumed.
    :param association: 'all': the front end's 'jpda' or 'gnn'.
    :param world: the obstacles (README, "Obstacles"): 'mission' for the mission's map (none:
        free space), a World, or None for free space whatever the mission says. The robot
        drives the grid path to each goal (its waypoints are the result's path); a goal
        with no path is reported unreachable to the planner, and no picture is taken.
    """
    t0 = time.perf_counter()
    truths = mission_truths(mission) if truths is None else np.asarray(truths, dtype=float)
    stereo = StereoModel(mission.sensor)
    rngs = noise_streams(seed, mission.n_targets)
    drop_rng = dropout_stream(seed)
    gate = None if gate_probability is None else chi2_gate(gate_probability)
    if isinstance(world, str):
        if world != 'mission':
            raise ValueError(f"world must be 'mission', a World or None, got {world!r}")
        world = World.from_mission(mission)
    filters = [TargetBelief(t.prior_mean, t.prior_cov, mission.sensor, noise, estimator, gate,
                            seed=belief_seed(seed, i), dropout=dropout, world=world)
               for i, t in enumerate(mission.targets)]
    if planner.search is None:
        planner.search = SearchPlanner(mission, noise, dropout, world=world)
    planner.world = planner.search.world = world
    white_rng, bias_rng = pose_noise_streams(seed)
    if pose_noise is not None:
        white = _three('white_stddev', pose_noise.white_stddev)
        bias = pose_noise.mission_bias(bias_rng)
        told = pose_noise.told()
    if detections not in DETECTION_MODES:
        raise ValueError(f"detections must be 'requested' or 'all', got {detections!r}")
    camera = None
    if detections == 'all':
        frontend = StereoFrontEnd(mission.sensor, clutter_rate=clutter_rate,
                                  association=association, dropout=dropout,
                                  gate_probability=0.999 if gate_probability is None
                                  else gate_probability)
        camera = (frontend, clutter_stream(seed), DetectionCounts(),
                  np.zeros(mission.n_targets, dtype=int))
    shown = []  # every picture as (detections, centre, heading, pose_cov)
    position = np.array(mission.robot.start, dtype=float)
    path = [position.copy()]
    pictures, unreachable = [], 0
    distance, steps, latencies, searches, prepares = 0.0, 0, [], [], []
    tic = time.perf_counter()
    planner.prepare(position)  # before the start, as the planner node does on its first pose
    prepares.append(time.perf_counter() - tic)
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
        goal = np.array(action.position, dtype=float)
        waypoints = np.stack([position, goal]) if world is None else world.path(position, goal)
        steps += 1
        if waypoints is None:
            unreachable += 1
            planner.report_unreachable()
            if on_step is not None:
                on_step(steps)
            continue
        distance += float(np.sum(np.linalg.norm(np.diff(waypoints, axis=0), axis=1)))
        path += [p.copy() for p in waypoints[1:]]
        # While the robot drives (the nodes do the same once the goal is out).
        tic = time.perf_counter()
        planner.prepare(goal)
        prepares.append(time.perf_counter() - tic)
        position = goal
        i = action.target
        pictures.append([float(position[0]), float(position[1]), float(action.heading), i])
        # the believed rig pose: truth + bias + white noise (the truth without pose noise)
        centre, heading, pose_cov = position, action.heading, None
        if pose_noise is not None:
            error = bias + white_rng.standard_normal(3) * white
            centre, heading = position + error[:2], float(action.heading + error[2])
            pose_cov = told
        if camera is not None:
            frontend, clutter_rng, counts, measured = camera
            picture = simulate_picture(stereo, frontend.intrinsics, truths,
                                       (position, action.heading), rngs, drop_rng,
                                       clutter_rng, noise, dropout, clutter_rate,
                                       (centre, heading), world=world)
            tight = [f.phase == FILTER for f in filters]
            follows = [int(np.argmin(np.sum((truths - f.x) ** 2, axis=1))) if t else -1
                       for f, t in zip(filters, tight)]
            own = [prior_log_density(f, f.x) for f in filters]  # once per picture
            names = np.array([[not tight[g] and tight[k] and  # as prior_names (rule 6)
                               prior_log_density(filters[g], filters[k].x) > own[k]
                               for k in range(len(filters))] for g in range(len(filters))])
            report = frontend.process(filters, picture.detections, centre, heading,
                                      pose_cov, requested=i)
            counts.add(picture.labels, report, tight, follows, names)
            shown.append((picture.detections, centre, heading, pose_cov))
            for outcome in report.targets:
                measured[outcome.index] += outcome.measured
            pictures[-1].append(int(report.outcome(i).measured))
            planner.report(report.outcome(i).measured)
            if on_step is not None:
                on_step(steps)
            continue
        dropped = drop_rng.random() < dropout
        seen = in_sight(stereo, truths[i], position, action.heading, world)
        meas = None if dropped or not seen else \
            stereo.simulate(truths[i], position, action.heading, rngs[i], mode=noise,
                            believed=(centre, heading))
        fused = False
        if meas is None:
            filters[i].miss(centre, heading)  # a miss is a measurement too
        else:
            try:
                fused = filters[i].detect(meas[0], meas[1], centre, heading,
                                          pose_cov).accepted
            except FilterInputError:
                fused = False
        pictures[-1].append(int(meas is not None))
        planner.report(fused)
        if on_step is not None:
            on_step(steps)
    result = summarize(mission, planner, filters, truths, path, distance, steps, noise, seed,
                       time.perf_counter() - t0, latencies, completed,
                       None if camera is None else camera[3])
    result.search_decisions, result.prepare_seconds = searches, prepares
    result.pictures, result.unreachable = pictures, unreachable
    if camera is not None:
        result.detections = camera[2]
        for picture in shown:
            result.detections.final += camera[0].labels(filters, *picture).tolist()
    return result


__all__ = ['CLOSED', 'DETECTION_MODES', 'DetectionCounts', 'FAILED', 'OPEN',
           'MissionResult', 'PoseNoise', 'TargetResult',
           'draw_truths', 'dropout_stream', 'mission_truths', 'noise_streams',
           'pose_noise_streams', 'run_mission']
