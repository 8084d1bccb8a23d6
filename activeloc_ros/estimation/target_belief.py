"""
One target's belief in both of its forms: a sample set until it is tight, then a filter.

Misses are measurements (README, "Misses are information"). A target starts as a
:class:`~activeloc_ros.estimation.sample_belief.SampleBelief` of its prior (unless the prior
is already tight); misses and detections update the samples. Once the samples are tight
(``SampleBelief.is_tight``) they are handed over to the Gaussian filter the mission runs
(world KF or pixel filter, :func:`~activeloc_ros.estimation.pixel_filter.make_target_filter`)
started from the samples' mean and covariance. After hand-over a miss is still fused: the
filter's Gaussian N(x, P) times (1 - p_d), moment-matched on a Gauss-Hermite rule
(GH_POINTS^2 nodes). The filter holds the belief only while it is tight: if the miss was
nearly impossible under it (probability below MISS_CONTRADICTION: it is over-confident), or
the moment match is no longer tight (tr P >= tight_trace), the search re-opens: a sample
belief of N(x, REINIT_INFLATION P + REOPEN_SIGMA_M^2 I) (x, P before the miss) times the
target's prior takes the miss. Without it a robot standing next to a target it could not
see (too close, or beside the field of view) retried the same view until max_misses, each
miss pushing the Gaussian further away (seen on hex10: 26 m off, tr P = 5400 m^2).

Rig pose uncertainty: ``detect(..., pose_cov=S)`` with S (3, 3) the covariance of the
picture's rig pose over (c_x, c_y, h). The world KF fuses y with R = Q + J S J^T,
J = [I | perp(x - c)]; the sample set and the pixel filter add J_u S J_u^T to their pixel
noise (:mod:`activeloc_ros.estimation.rig_pose`). The Jacobians are taken at the filter's
estimate x once it holds the belief (it is tight), at the measured point y while searching:
far from the rig the measured depth can be off by half, and at y the yaw term
(proportional to the depth) came out too small exactly when the depth did (measured on the
test's small mission, 0.03 rad yaw noise: 6/80 final estimates beyond the 99.9 % ellipse at
y, 0/80 at x). A miss is fused at the pose as given: the
pose covariance is not used for the detection probability. None (the default) is an exact
pose, the updates as before bit for bit.

Obstacles: ``world`` (a :class:`~activeloc_ros.world.world.World`, or None for free space)
is the belief's one source of the line of sight: the sample set and the filter's miss take
it into p_d (p_d 1[line of sight]), and setting the attribute (when a map arrives) hands it
to the sample set too. It is not part of the persisted state.

The kf node and the direct loop both hold one of these per target, so that a mission in
one process and over DDS stay identical.
"""

import copy
from dataclasses import dataclass
import math
from typing import Optional, Tuple

from activeloc_ros.estimation.detection import check_dropout, check_mode, detection_probability
from activeloc_ros.estimation.kalman import (
    check_cov, check_vector, FilterInputError, MAX_CONSECUTIVE_REJECTIONS, REINIT_INFLATION,
    state_cov, StaticTargetKF,
)
from activeloc_ros.estimation.pixel_filter import (
    make_target_filter, MIN_DEPTH_M, pixels_from_point, PixelStereoFilter,
)
from activeloc_ros.estimation.rig_pose import (
    filter_pose_cov, pixel_pose_covariance, pose_measurement_covariance,
)
from activeloc_ros.estimation.sample_belief import (
    BRANCH_MIN, DEFAULT_N_SAMPLES, SampleBelief, TIGHT_TRACE_M2,
)
from activeloc_ros.estimation.stereo import StereoModel, world_to_camera
from activeloc_ros.persistence import StateError, StateReader, to_json
import numpy as np

SEARCH, FILTER = 'search', 'filter'
FUSED, REJECTED, NEGATIVE = 'fused', 'rejected', 'negative'

GH_POINTS = 12
"""Gauss-Hermite nodes per axis of a miss's moment match after hand-over."""

HARD_BRANCH = 0.99
"""A tight belief takes a picture's most probable branch alone only if it has at least this
share of the association's probability; else the moment match of the branches
(:meth:`TargetBelief._merge_branches`)."""

MISS_CONTRADICTION = 1e-3
"""A miss less likely than this under the belief (filter or samples) re-opens the search."""

MAX_SEARCH_REOPENS = 4
"""A collapsed search a miss refutes re-opens from the prior only while the belief has
re-opened fewer times than this (TargetBelief._reopen_searched_out)."""

MISS_EVIDENCE_NATS = math.log(1e3)
"""Evidence against a tight belief, sum of -log(1 - P_D) over the pictures it missed since its
last detection, at which its search re-opens: a right filter misses so many with probability
at most 10^-3 (:meth:`TargetBelief.note_picture`; the front end's clutter evidence adds to
it, and makes that more often)."""

REOPEN_SIGMA_M = 5.0
"""Least spread (m) of a re-opened search: a contradicted filter is wrong by more than its P
(the innermost view ring of the presets is 3.6 m from the estimate)."""


@dataclass
class BeliefUpdate:
    """
    Outcome of one observation.

    result: FUSED (a detection was fused), REJECTED (it was not: gate, posterior, or
    impossible under the belief) or NEGATIVE (a miss was fused); handed_over: the samples
    became tight and the filter took over; reinitialised: a recovery reset the state.
    """

    result: str
    reason: str = ''
    mahalanobis2: float = math.nan
    handed_over: bool = False
    reinitialised: bool = False

    @property
    def accepted(self) -> bool:
        """Return True unless the observation was rejected."""
        return self.result != REJECTED


def belief_seed(seed: int, index: int) -> list:
    """
    Return the seed of target `index`'s sample belief in a mission seeded with `seed`.

    The kf node and the direct loop both use it; [seed, index] seeds the sensor's noise of
    that target, so the belief gets its own stream.
    """
    return [int(seed), int(index), 1]


def _hermite_rule(n: int):
    """Return standard-normal nodes (n*n, 2) and weights (n*n,) of a product GH rule."""
    u, w = np.polynomial.hermite_e.hermegauss(n)  # weight exp(-u^2 / 2)
    w = w / w.sum()
    uu, vv = np.meshgrid(u, u, indexing='ij')
    ww = np.outer(w, w)
    return np.stack([uu.ravel(), vv.ravel()], 1), ww.ravel()


_NODES, _NODE_WEIGHTS = _hermite_rule(GH_POINTS)


class TargetBelief:
    """
    The belief of one static target: samples until tight, then the mission's filter.

    :param x0: prior mean (2,); P0: prior covariance (2, 2), symmetric positive definite.
    :param sensor: the stereo rig (SensorConfig).
    :param mode: the sensor's noise mode, 'gaussian' or 'pixel' (its detection model).
    :param estimator: the filter after hand-over ('world', 'pixel' or 'pixel_iekf').
    :param gate: the filter's chi-square gate, or None.
    :param seed: seed of the sample belief's own Generator.
    :param dropout: probability in [0, 1] that a visible target yields nothing.
    :param max_rejections: the filter's lock-out recovery bound (None: never restart).
    :param world: the World whose obstacles hide the target, or None (free space).
    """

    def __init__(self, x0, P0, sensor, mode: str, estimator: str = 'world',
                 gate: Optional[float] = None, seed=0, n_samples: int = DEFAULT_N_SAMPLES,
                 dropout: float = 0.0, tight_trace: float = TIGHT_TRACE_M2,
                 max_rejections: Optional[int] = MAX_CONSECUTIVE_REJECTIONS, world=None):
        x0 = check_vector('prior mean', x0)
        P0 = check_cov('prior covariance', P0)
        self.prior = (x0.copy(), P0.copy())
        self.sensor = sensor
        self.stereo = StereoModel(sensor)
        self.mode = check_mode(mode)
        self.estimator = estimator
        self.gate = gate
        self.max_rejections = max_rejections
        self.dropout = check_dropout(dropout)
        self.n_negative = 0
        self.n_reopened = 0
        self.miss_evidence = 0.0  # nats against a tight belief since its last detection
        self._seed = seed
        self._n_samples = n_samples
        self._tight_trace = tight_trace
        self._world = world
        self.samples: Optional[SampleBelief] = None
        self.filter = self._new_filter(x0, P0)  # also refuses a bad estimator name
        if not float(np.trace(P0)) < tight_trace:
            self._new_samples(x0, P0)

    def _new_filter(self, x, P):
        """Return the mission's filter started at N(x, P) (the belief holds it from now)."""
        self.samples = None
        self.filter = make_target_filter(self.estimator, x, P, self.sensor, self.gate,
                                         self.max_rejections)
        return self.filter

    def _new_samples(self, x, P) -> None:
        """Start the sample set at N(x, P); each re-opening draws from a stream of its own."""
        seed = self._seed if not self.n_reopened else \
            [*np.atleast_1d(self._seed).tolist(), self.n_reopened]
        self.samples = SampleBelief(x, P, self.sensor, self.mode, n_samples=self._n_samples,
                                    seed=seed, dropout=self.dropout,
                                    tight_trace=self._tight_trace, world=self._world)
        self.filter = None

    @property
    def world(self):
        """Return the World whose obstacles hide the target (None: free space)."""
        return self._world

    @world.setter
    def world(self, world) -> None:
        # One source of truth: the sample set asks the same world.
        self._world = world
        if self.samples is not None:
            self.samples.world = world

    # --- state -----------------------------------------------------------------------
    @property
    def phase(self) -> str:
        """Return SEARCH while the belief is a sample set, FILTER after hand-over."""
        return SEARCH if self.samples is not None else FILTER

    @property
    def x(self) -> np.ndarray:
        """Return the estimate (2,): the samples' mean, or the filter's."""
        return self.samples.mean if self.samples is not None else self.filter.x

    @property
    def P(self) -> np.ndarray:
        """Return the covariance (2, 2): the samples' (honestly wide), or the filter's."""
        return self.samples.cov if self.samples is not None else self.filter.P

    def cloud(self) -> Optional[Tuple[np.ndarray, np.ndarray]]:
        """Return (samples (N, 2), weights (N,)) while searching, else None."""
        if self.samples is None:
            return None
        return self.samples.samples, self.samples.weights

    # --- crash-safe state (activeloc_ros.persistence) --------------------------------
    def state(self) -> dict:
        """
        Return the belief's state as a JSON tree: its phase, the sample set or the filter.

        ``{"type": "target_belief", <configuration>, "phase": "search" | "filter",
        "n_negative", "n_reopened", "miss_evidence" (:meth:`note_picture`), "prior_mean",
        "prior_cov" (what :meth:`reopen` starts from), "samples": SampleBelief.state() | null,
        "filter": StaticTargetKF.state() | PixelStereoFilter.state() | null}``.
        """
        return to_json({
            'type': 'target_belief', 'mode': self.mode, 'estimator': self.estimator,
            'gate': self.gate, 'max_rejections': self.max_rejections,
            'dropout': self.dropout, 'seed': self._seed, 'n_samples': self._n_samples,
            'tight_trace': self._tight_trace, 'phase': self.phase,
            'n_negative': self.n_negative, 'n_reopened': self.n_reopened,
            'miss_evidence': self.miss_evidence, 'prior_mean': self.prior[0].tolist(),
            'prior_cov': self.prior[1].tolist(),
            'samples': None if self.samples is None else self.samples.state(),
            'filter': None if self.filter is None else self.filter.state(),
        }, 'target_belief')

    def restore(self, state, where: str = 'belief') -> None:
        """
        Continue from `state` (of :meth:`state`), exactly as the belief that wrote it.

        Validated whole before anything changes: raises StateError (a ValueError) naming
        the field for a malformed state or one written under another configuration (noise
        mode, estimator, gate, seed, sample count, ...).
        """
        r = StateReader(state, where)
        r.same('type', 'target_belief', 'this object (a target belief)')
        for key, value in (('mode', self.mode), ('estimator', self.estimator),
                           ('gate', self.gate), ('max_rejections', self.max_rejections),
                           ('dropout', self.dropout), ('seed', to_json(self._seed)),
                           ('n_samples', self._n_samples), ('tight_trace', self._tight_trace)):
            r.same(key, value, 'this belief')
        phase = r.text('phase', (SEARCH, FILTER))
        n_negative, n_reopened = r.integer('n_negative', 0), r.integer('n_reopened', 0)
        prior = (r.numbers('prior_mean', (2,)), state_cov(r, 'prior_cov'))
        miss_evidence = r.number('miss_evidence')
        if miss_evidence < 0.0:
            raise StateError(f'{r.path("miss_evidence")}: {miss_evidence} is negative')
        if r.is_null('samples') == (phase == SEARCH) or \
                r.is_null('filter') == (phase == FILTER):
            raise StateError(f'{where}: a {phase!r} belief holds '
                             f'{"samples" if phase == SEARCH else "a filter"} and nothing else')
        samples = target_filter = None
        if phase == SEARCH:
            samples = SampleBelief(np.zeros(2), np.eye(2), self.sensor, self.mode,
                                   n_samples=self._n_samples, seed=0, dropout=self.dropout,
                                   tight_trace=self._tight_trace, world=self._world)
            samples.restore(r.raw('samples'), r.path('samples'))
        else:
            target_filter = make_target_filter(self.estimator, np.zeros(2), np.eye(2),
                                               self.sensor, self.gate, self.max_rejections)
            target_filter.restore(r.raw('filter'), r.path('filter'))
        self.samples, self.filter = samples, target_filter
        self.n_negative, self.n_reopened = n_negative, n_reopened
        self.prior, self.miss_evidence = prior, miss_evidence

    # --- association (activeloc_ros.perception) --------------------------------------
    def detection_probability(self, centre, heading) -> float:
        """
        Return P_D = E[p_d(x)] of a picture from (centre (2,), heading) under the belief.

        The samples' sum_i w_i p_d(x_i) while searching; the filter's Gaussian on the miss
        update's Gauss-Hermite rule after hand-over.
        """
        centre = check_vector('rig centre', centre)
        heading = float(check_vector('heading', [heading], 1)[0])
        if self.samples is not None:
            return float(self.samples.detectable_mass(centre[None], np.array([heading]))[0])
        return float(_NODE_WEIGHTS @ self._node_detection(centre, heading)[1])

    def predictive(self, y, Q, centre, heading, pose_cov=None) -> Tuple[float, float]:
        """
        Return (log p(y), Mahalanobis^2) of a detection y (2,), Q (2, 2) before fusing it.

        p(y) is the belief's predictive density of the triangulated point (per m^2): the
        sample set's kernel mixture (SampleBelief.predictive), the world filter's N(y; x, P +
        Q + J S J^T), or the pixel filter's N(z; h(x), H P H^T + R) |det dz/dy| at y (f^2 b /
        Z^3). Mahalanobis^2 is the filter's innovation's (the samples': the least kernel's),
        what the gate compares with chi-square. (-inf, inf) behind the camera. No change.

        Raises FilterInputError for a malformed input.
        """
        y = check_vector('measurement', y)
        Q = check_cov('measurement covariance', Q)
        centre = check_vector('rig centre', centre)
        heading = float(check_vector('heading', [heading], 1)[0])
        pose_cov = filter_pose_cov(pose_cov)
        if self.samples is not None:
            return self.samples.predictive(y, Q, centre, heading, pose_cov)
        x, P = self.filter.x, self.filter.P
        if isinstance(self.filter, StaticTargetKF):
            R = Q if pose_cov is None else Q + pose_measurement_covariance(x, centre, pose_cov)
            S, nu = P + R, y - x  # S = P + Q + J S J^T
            log_jac = 0.0
        else:
            cam = world_to_camera(y, centre, heading)
            if not cam[1] > MIN_DEPTH_M:
                return -math.inf, math.inf
            z = pixels_from_point(self.stereo, y, centre, heading)
            R = None if pose_cov is None else self.stereo.sigma ** 2 * np.eye(2) + \
                pixel_pose_covariance(self.stereo, x, centre, heading, pose_cov)
            nu, S = self.filter.innovation(z, centre, heading, R)  # S = H P H^T + R
            if not np.all(np.isfinite(S)):
                return -math.inf, math.inf
            log_jac = math.log(self.stereo.f ** 2 * self.stereo.b) - 3.0 * math.log(cam[1])
        m2 = float(nu @ np.linalg.solve(S, nu))
        log_p = -0.5 * m2 - 0.5 * math.log(float(np.linalg.det(S))) - math.log(2.0 * math.pi)
        return log_p + log_jac, m2

    def detection_density(self, y, Q, centre, heading, pose_cov=None,
                          log_seen: Optional[float] = None) -> Tuple[float, float]:
        """
        Return (log p(y, visible), Mahalanobis^2) of a detection y (2,), Q (2, 2); no change.

        p(y, visible) = integral of 1[visible(x)] l(y | x) over the belief, the density (per
        m^2) that the target is where the picture sees it and yields y there (dropout
        apart): the sample set's visible kernels (SampleBelief.predictive), and for the
        filter P(visible) p(y) with P(visible) on its Gauss-Hermite nodes and p(y) its
        predictive (:meth:`predictive`): the textbook P_D N(y; y_hat, S) of JPDA, P_D
        without the pixel-mode factor (a truncation of the measured disparity, not a
        thinning). Measured against grid integration of a filter across the sensor's range
        (README, "Detections, association and clutter"): within 3 % where P(visible) >= 0.5,
        0.4 times the truth at P(visible) = 0.03 with the detection inside the range.
        Mahalanobis^2 is :meth:`predictive`'s.

        :param log_seen: :meth:`log_seen_probability` of this picture, if the caller scoring
            several detections of it has it already (None: computed here).
        """
        log_p, m2 = self.predictive(y, Q, centre, heading, pose_cov)
        if not math.isfinite(log_p):
            return log_p, m2
        if log_seen is None:
            log_seen = self.log_seen_probability(centre, heading)
        if log_seen == -math.inf:
            return -math.inf, m2
        return log_p + log_seen, m2

    def log_seen_probability(self, centre, heading) -> float:
        """
        Return the log of the factor :meth:`detection_density` puts on the predictive.

        log P(visible) of a picture from (centre (2,), heading) on the filter's
        Gauss-Hermite nodes (-inf if none is in view); 0 for the sample set, whose
        predictive leaves the unseen kernels out itself. It depends on the picture only, not
        on the detection.
        """
        if self.samples is not None:
            return 0.0
        centre = check_vector('rig centre', centre)
        heading = float(check_vector('heading', [heading], 1)[0])
        visible = detection_probability(self.stereo, self._filter_nodes(), centre, heading,
                                        'gaussian', world=self._world) > 0.0
        p_visible = float(_NODE_WEIGHTS @ visible)
        return math.log(p_visible) if p_visible > 0.0 else -math.inf

    def reopen(self, why: str) -> BeliefUpdate:
        """
        Start the search again from the prior (a new sample stream): the belief was wrong.

        The front end calls it for a target whose tight belief sits on the object another
        target holds (two targets are two objects): the search then finds its own.
        """
        self.n_reopened += 1
        self._new_samples(*self.prior)
        return BeliefUpdate(NEGATIVE, f'search re-opened from the prior: {why}',
                            reinitialised=True)

    def note_picture(self, missed: bool, p_detect: float,
                     log_elsewhere: float = 0.0) -> Optional[BeliefUpdate]:
        """
        Weigh a tight belief's misses against it; re-open its search when they refute it.

        A filter sure of the wrong place labels its own target's detections clutter (they
        fall outside its gate) and takes each picture as a miss, and a filter at the edge of
        the sensor's range drifts away from the camera with every miss (each one moves its
        mean to E[x | miss]) until it gates clutter: the measurement path's lock-out
        recovery never sees a rejection. A miss of probability P_D under the filter is
        1 / (1 - P_D) times likelier if the target is not where the filter says, so the
        evidence against it is the sum of -log(1 - P_D) over its misses since its last
        detection (a fused detection, or a search, starts it again at 0). A picture whose
        detections the filter left to clutter adds what they say for "elsewhere":
        `log_elsewhere`. At MISS_EVIDENCE_NATS the search re-opens around the filter, as a
        contradicted miss does (:meth:`_reopen_around_filter`). Returns that update, or None.

        :param missed: the picture counted as a miss of this target (it was in view).
        :param p_detect: the picture's P_D under the belief before the picture, in [0, 1].
        :param log_elsewhere: log of how much likelier the picture's other detections are if
            the target is not where the filter says (one of them may be it) than if it is,
            >= 0 (the front end's rule 7); 0 counts the miss alone.
        """
        log_elsewhere = float(log_elsewhere)
        if not (math.isfinite(log_elsewhere) and log_elsewhere >= 0.0):
            raise ValueError(f'log_elsewhere must be a finite number >= 0, got {log_elsewhere!r}')
        if self.samples is not None or not missed:
            self.miss_evidence = 0.0
            return None
        self.miss_evidence -= math.log1p(-min(max(float(p_detect), 0.0), 1.0 - 1e-12))
        self.miss_evidence += log_elsewhere
        if self.max_rejections is None or self.miss_evidence < MISS_EVIDENCE_NATS:
            return None
        evidence, self.miss_evidence = self.miss_evidence, 0.0
        self._reopen_around_filter()
        return BeliefUpdate(NEGATIVE, f'misses {evidence:.1f} nats less likely under the '
                            f'filter than elsewhere: search re-opened', reinitialised=True)

    def associate(self, centre, heading, beta_miss: float, detections,
                  pose_cov=None, choice: Optional[int] = None) -> BeliefUpdate:
        """
        Fuse a picture whose detections are this target's with probabilities beta.

        `detections`: [(y (2,), Q (2, 2), beta_j)]; beta_miss + sum beta_j = 1. While
        searching, the sample set takes the whole mixture (SampleBelief.associate): a
        wide belief keeps the hypotheses until later pictures tell them apart. A tight
        belief takes the branch `choice` (0: the miss, k: detections[k - 1]; None: the most
        probable), a detection (:meth:`detect`) or a miss (:meth:`miss`), when that branch
        holds at least HARD_BRANCH of the probability: the pixel filter's batch of
        measurements cannot hold a mixture. Otherwise it takes the moment match of the
        branches (:meth:`_merge_branches`, the PDA filter's update): on a close layout a
        filter missed its object (P_D 0.87), took a false detection on its predictive at
        beta 0.53, settled 0.7 m off sure to 1.4 cm, and the mission ended with an object
        never found.

        The result is FUSED if `choice` is a detection, else NEGATIVE.
        """
        weights = [beta_miss] + [b for _, _, b in detections]
        best = int(np.argmax(weights)) if choice is None else int(choice)
        if not 0 <= best <= len(detections):
            raise ValueError(f'choice must be in [0, {len(detections)}], got {choice!r}')
        if self.samples is None and detections and max(weights) < HARD_BRANCH * sum(weights):
            merged = self._merge_branches(centre, heading, weights, detections, pose_cov,
                                          best)
            if merged is not None:
                return merged
        if self.samples is None or len(detections) == 0 or max(weights) >= 1.0 - BRANCH_MIN:
            if best == 0:
                return self.miss(centre, heading)
            y, Q, _ = detections[best - 1]
            return self.detect(y, Q, centre, heading, pose_cov)
        try:
            self.samples.associate(centre, heading, beta_miss, detections, pose_cov)
        except FilterInputError:
            raise
        except ValueError as err:
            if best == 0:
                return self._reopen_searched_out(centre, heading, f'the picture was '
                                                 f'impossible under the belief ({err})')
            y, Q, _ = detections[best - 1]
            return self._restart_from(y, Q, str(err))
        result = NEGATIVE if best == 0 else FUSED
        if best == 0:
            self.n_negative += 1
        return self._hand_over_if_tight(result)

    def _merge_branches(self, centre, heading, weights, detections, pose_cov,
                        best: int) -> Optional[BeliefUpdate]:
        """
        Fuse an uncertain picture into the filter as the moment match of its branches (PDA).

        Each branch (0: the miss, k: detections[k - 1]) of weight beta_b >= BRANCH_MIN is
        applied to a copy of the filter, giving N(x_b, P_b); the filter becomes

            x = sum_b beta_b x_b,  P = sum_b beta_b (P_b + (x_b - x)(x_b - x)^T)

        (a pixel filter rebased there, its batch folded into the new prior), keeping the
        counters of branch `best`. A branch the filter's own gate rejects is dropped. None
        (the filter untouched) when a branch would re-open the search, no branch is left,
        or the match is not tight: the caller then takes branch `best` alone.
        """
        total = float(sum(weights))
        saved = self.filter
        counters = (self.n_negative, self.n_reopened, self.miss_evidence)
        branches = []  # (beta, filter after the branch, branch)
        for b, w in enumerate(weights):
            if w < BRANCH_MIN * total:
                continue
            self.filter = copy.deepcopy(saved)
            try:
                if b == 0:
                    update = self.miss(centre, heading)
                else:
                    y, Q, _ = detections[b - 1]
                    update = self.detect(y, Q, centre, heading, pose_cov)
                after, reopened = self.filter, self.samples is not None or \
                    update.reinitialised
            finally:  # a malformed input raises with the belief as it was
                self.samples, self.filter = None, saved
                self.n_negative, self.n_reopened, self.miss_evidence = counters
            if reopened:
                return None
            if update.result != REJECTED:
                branches.append((w, after, b))
        if not branches:
            return None
        beta = np.array([w for w, _, _ in branches])
        beta = beta / beta.sum()
        xs = np.array([f.x for _, f, _ in branches])
        x = beta @ xs  # x = sum_b beta_b x_b
        d = xs - x
        P = np.einsum('b,bij->ij', beta, np.array([f.P for _, f, _ in branches])) + \
            (beta[:, None] * d).T @ d  # sum_b beta_b (P_b + d_b d_b^T)
        P = 0.5 * (P + P.T)
        if not float(np.trace(P)) < self._tight_trace:
            return None
        self.filter = next((f for _, f, b in branches if b == best),
                           branches[int(np.argmax(beta))][1])
        self._set_filter(x, P)
        if best == 0:
            self.n_negative += 1
        return BeliefUpdate(NEGATIVE if best == 0 else FUSED,
                            f'moment match of {len(branches)} association branches')

    # --- updates ---------------------------------------------------------------------
    def detect(self, y, Q, centre, heading, pose_cov=None) -> BeliefUpdate:
        """
        Fuse a triangulated point y (2,) with covariance Q (2, 2) seen from (centre, heading).

        :param pose_cov: covariance (3, 3) of that rig pose over (c_x, c_y, h), or None
            (exact; see the module docstring).

        Raises FilterInputError (a ValueError) for malformed inputs, leaving the belief
        unchanged.
        """
        y = check_vector('measurement', y)
        Q = check_cov('measurement covariance', Q)
        centre = check_vector('rig centre', centre)
        Q_pose = Q  # R = Q + J S J^T: what the world KF fuses
        pose_cov = filter_pose_cov(pose_cov)
        if pose_cov is not None:
            # J at the filter's estimate once there is one: a far measurement's depth can be
            # off by half (pixel noise), and the yaw term J S J^T grows with the depth.
            at = y if self.filter is None else self.filter.x
            Q_pose = Q + pose_measurement_covariance(at, centre, pose_cov)
        if self.samples is not None:
            try:
                self.samples.detect(y, Q, centre, heading, pose_cov)
            except FilterInputError:
                raise
            except ValueError as err:
                return self._restart_from(y, Q_pose, str(err))
            return self._hand_over_if_tight(FUSED)
        if isinstance(self.filter, StaticTargetKF):
            result = self.filter.update(y, Q_pose)
        else:
            result = self.filter.update_point(y, centre, heading, pose_cov)
        return BeliefUpdate(FUSED if result.accepted else REJECTED, result.reason,
                            result.mahalanobis2, reinitialised=result.reinitialised)

    def _restart_from(self, y, Q, why: str) -> BeliefUpdate:
        """
        Restart from a detection the sample belief cannot explain: N(y, REINIT_INFLATION Q).

        The sensor model has no false detections, so such a detection says the belief is
        wrong; the filters' lock-out recovery restarts from the measurement the same way.
        Rejecting it instead left the belief unchanged, and the search took the same view
        again (seen on hex10: a target 1 cm from the camera, 60 times).
        """
        P = REINIT_INFLATION * Q
        self.n_reopened += 1
        tight = float(np.trace(P)) < self._tight_trace
        if tight:
            self._new_filter(y, P)
        else:
            self._new_samples(y, P)
        return BeliefUpdate(FUSED, f'restarted from the measurement ({why})',
                            handed_over=tight, reinitialised=True)

    def miss(self, centre, heading) -> BeliefUpdate:
        """
        Fuse a picture from (centre (2,), heading) that measured nothing.

        The pose is taken as exact here: its covariance is not used for the detection
        probability (a tight belief's moment match and a search's p_d are far less
        sensitive to it than a measurement is).

        Raises FilterInputError for a non-finite pose, leaving the belief unchanged.
        """
        centre = check_vector('rig centre', centre)
        heading = float(check_vector('heading', [heading], 1)[0])
        self.n_negative += 1
        if self.samples is not None:
            collapsed = float(np.trace(self.samples.cov)) < self._tight_trace
            probability = self.samples.miss(centre, heading)
            if probability < MISS_CONTRADICTION and collapsed and \
                    self.n_reopened < MAX_SEARCH_REOPENS:
                return self._reopen_searched_out(centre, heading, f'a miss of probability '
                                                 f'{probability:.3g} under the belief')
            return BeliefUpdate(NEGATIVE)
        return self._filter_miss(centre, heading)

    def _reopen_searched_out(self, centre, heading, why: str) -> BeliefUpdate:
        """
        Start the search again from the prior, with this miss: the samples were wrong.

        A miss below MISS_CONTRADICTION under a search collapsed as tight as a filter
        (tr(cov) below the hand-over's bound: a search that could not be handed over, its
        samples on too few points) says the belief was wrong, as under a filter, and that
        the sample set has lost the target's support: a miss of P_D 0.998 had left a few
        samples 10 m away, which the next misses (each of probability below 10^-3) could not
        move. Kept, the planner looked at them 60 times and gave the target up (close
        layout, one false detection per picture). A wide search that a miss refutes is not
        re-opened: its prior is what the view refuted, and re-opened from it on every such
        miss, a 2-target mission in gaussian mode (p_d = 1 in view) lost its searches' misses
        224 times and ran 6607 steps instead of 168; collapsed searches there, on clutter,
        were refuted 28 times in 800 pictures, hence the bound MAX_SEARCH_REOPENS on the
        belief's re-openings, beyond which a refuted search stays as it is (the planner
        then gives the target up, as it did before this rule).

        If this view refutes the prior as well (a fresh search from the prior finds the miss
        below MISS_CONTRADICTION too), re-opening cannot help: the samples are kept.
        """
        kept, n_reopened = self.samples, self.n_reopened
        update = self.reopen(f'{why}: searched out')
        if self.samples.miss(centre, heading) < MISS_CONTRADICTION:
            self.samples, self.n_reopened = kept, n_reopened  # as if never re-opened
            return BeliefUpdate(NEGATIVE, f'{why}, and under the prior too')
        return update

    def _filter_nodes(self) -> np.ndarray:
        """Return the filter's Gauss-Hermite nodes (n, 2), x + L u (L L^T = P)."""
        return self.filter.x + _NODES @ np.linalg.cholesky(self.filter.P).T

    def _node_detection(self, centre, heading):
        """Return the filter's Gauss-Hermite nodes (n, 2) and their p_d (n,) of a picture."""
        pts = self._filter_nodes()
        return pts, detection_probability(self.stereo, pts, centre, heading, self.mode,
                                          self.dropout, world=self._world)

    def _reopen_around_filter(self) -> None:
        """
        Re-open the search around the filter, within the target's prior.

        The search starts at N(x, S) times the prior N(x0, P0) (a Gaussian), S =
        REINIT_INFLATION P + REOPEN_SIGMA_M^2 I: near where the filter was, but never
        forgetting the prior. Centred on the filter alone, a belief re-opened again and
        again walked away from its prior: on hex10 at one false detection per picture one
        ended 70 m (7 sigma) from its prior's mean, on its neighbour's object.
        """
        x, P = self.filter.x, self.filter.P
        x0, P0 = self.prior
        S_inv = np.linalg.inv(REINIT_INFLATION * P + REOPEN_SIGMA_M ** 2 * np.eye(2))
        P0_inv = np.linalg.inv(P0)
        P_new = np.linalg.inv(S_inv + P0_inv)  # (S^-1 + P0^-1)^-1
        x_new = P_new @ (S_inv @ x + P0_inv @ x0)  # P_new (S^-1 x + P0^-1 x0)
        self.n_reopened += 1
        self._new_samples(x_new, 0.5 * (P_new + P_new.T))

    def _hand_over_if_tight(self, result: str) -> BeliefUpdate:
        """Hand the samples over to the filter if they are tight; the update of `result`."""
        if not self.samples.is_tight():
            return BeliefUpdate(result)
        try:
            check_cov('samples covariance', self.samples.cov)
        except FilterInputError:
            return BeliefUpdate(result)  # too degenerate for a filter yet: keep the samples
        self._new_filter(self.samples.mean, self.samples.cov)
        return BeliefUpdate(result, handed_over=True)

    def _filter_miss(self, centre, heading) -> BeliefUpdate:
        pts, p_d = self._node_detection(centre, heading)
        w = _NODE_WEIGHTS * (1.0 - p_d)  # w (1 - p_d)
        total = float(w.sum())
        if total >= MISS_CONTRADICTION:
            w = w / total
            x_new = w @ pts  # E[x | miss]
            d = pts - x_new
            P_new = (w[:, None] * d).T @ d  # Cov[x | miss]
            P_new = 0.5 * (P_new + P_new.T)
            try:
                np.linalg.cholesky(P_new)
            except np.linalg.LinAlgError:
                pass  # too few nodes left to carry a covariance: re-open the search
            else:
                if float(np.trace(P_new)) < self._tight_trace:
                    self._set_filter(x_new, P_new)
                    return BeliefUpdate(NEGATIVE)
        self._reopen_around_filter()
        self.samples.miss(centre, heading)
        return BeliefUpdate(NEGATIVE, f'miss of probability {total:.3g} under the filter: '
                            f'search re-opened', reinitialised=True)

    def _set_filter(self, x, P) -> None:
        if isinstance(self.filter, PixelStereoFilter):
            self.filter.rebase(x, P)
        else:
            self.filter.x, self.filter.P = np.array(x, dtype=float), np.array(P, dtype=float)
