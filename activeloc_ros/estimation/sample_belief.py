"""
Sample belief of one target that is not yet tight: misses are measurements.

A Gaussian cannot hold what a miss says ("the target is probably not where this view would
have seen it"), so until its belief is tight a target is N weighted samples x_i (N, 2) with
normalised weights w_i (N,) of the exact posterior

    pi(x) = N(x; x0, P0) prod_misses (1 - p_d(x)) prod_detections 1[visible(x)] l(y | x)

with p_d from :func:`~activeloc_ros.estimation.detection.detection_probability` and l the
measurement density (gaussian: N(y; x, Q); pixel: N(z; h(x), sigma^2 I), z the pixels of y).
With obstacles (``world``, a :class:`~activeloc_ros.world.world.World`; None: free space)
p_d and the indicator include the line of sight, 1[visible(x)] 1[sees(c, x)]: a miss does
not lower the samples behind a wall, and no detection comes from behind one. The world is
not part of the persisted state: it comes from the mission (or the map topic).
The belief keeps its observations, so pi can be evaluated at any point (``log_target``, in
O(N) per observation).

* ``miss``: w_i <- w_i (1 - p_d(x_i)), normalised. The normaliser is the probability the
  belief gave that miss; its log accumulates in ``log_evidence``.
* ``detect``: a Gaussian-sum proposal. Each sample is the centre of a kernel N(mu_i, h^2 C)
  (C the weighted sample covariance) updated by its own Kalman step (pixel: an iterated EKF
  on the pixels) and weighted by its predictive likelihood; N samples x_j are drawn from
  that posterior mixture q and weighted by pi(x_j) / q(x_j). Weighting the old samples by
  the exact likelihood degenerates: at close range it is far narrower than their spacing.
  The importance weights make the result exact in the limit, whatever the linearisation
  error of the kernels (measured on a 3 m pixel-mode fix: the EKF alone gives 19 times the
  lateral variance, the iterated EKF alone -14 % on the variances) and whatever a kernel
  puts where the target cannot be (outside the view, or where a miss would have seen it).
  Evaluating q costs O(N K) for the K kernels that carry weight.
* Regularisation (resample-move, Gilks & Berzuini 2001): when the effective sample size
  drops below N / 2 the samples are resampled (systematic) and moved by MOVE_STEPS
  Metropolis steps with proposal N(x, h^2 C), which leave pi invariant. Jittering instead
  (a regularised particle filter) smooths the sharp edge a miss leaves: measured against a
  grid, about +8 % on a posterior variance after three misses and a detection.

Kernels are shrunk towards the weighted mean m, mu_i = a x_i + (1 - a) m with
a = sqrt(1 - h^2) (Liu & West 2001), so the kernel mixture has the samples' mean and
covariance exactly (a^2 C + h^2 C = C). The bandwidth is Silverman's for d = 2,
h = bandwidth (4 / (N (d + 2)))^(1 / (d + 4)) = bandwidth N^(-1/6).

Rig pose uncertainty (``detect(..., pose_cov=S)``, S (3, 3) over (c_x, c_y, h)): in
gaussian mode the detection's covariance is Q + J S J^T, J = [I | perp(y - c)]; in pixel
mode the pixel noise is sigma^2 I + J_u S J_u^T, J_u = d u / d(c, h) at y
(:mod:`activeloc_ros.estimation.rig_pose`). A miss uses the pose as given: the pose
covariance does not enter p_d (a pose error shifts the view's edges by far less than the
spread of a belief that is not yet tight).

Every random draw comes from the belief's own Generator in a fixed order (construction: N x 2
normals; a detection or a picture: one uniform, N x 2 normals, and for each population Monte
Carlo pass of a picture one uniform, N x 2 normals; a resample-move: one uniform, then per
step N x 2 normals and N uniforms), so the same seed and inputs give bit-identical beliefs
in the kf node and in the direct loop.
"""

import math
from typing import List, Optional, Tuple

from activeloc_ros.estimation.detection import (
    check_dropout, check_mode, detection_probability,
)
from activeloc_ros.estimation.gaussian_sum import (
    chol2, gaussian_logpdf, inv2, kalman_components, logsumexp, mixture_logpdf,
    systematic_resample, weighted_moments,
)
from activeloc_ros.estimation.kalman import (
    check_cov, check_vector, chi2_gate, FilterInputError, state_cov,
)
from activeloc_ros.estimation.pixel_filter import MIN_DEPTH_M, pixels_from_point
from activeloc_ros.estimation.rig_pose import (
    filter_pose_cov, pixel_pose_covariance, pose_measurement_covariance,
)
from activeloc_ros.estimation.stereo import (
    camera_to_world, rotation, StereoModel, world_to_camera,
)
from activeloc_ros.persistence import restore_rng, rng_state, StateError, StateReader, to_json
import numpy as np

DEFAULT_N_SAMPLES = 1000
"""
Samples per belief: the knee of accuracy against time (measured, prior 3 m x 2 m, three
misses then one detection at 12 m or 3 m, 12 seeds, against a grid; rms error of the
posterior standard deviations / of the mean in posterior standard deviations; time of the
four updates; detectable_mass over 1200 views):

======  ==================  ==================  ===========  ===================
N       sd error gauss/pix  mean error g/p      updates g/p  detectable_mass g/p
======  ==================  ==================  ===========  ===================
500     3.3 % / 4.3 %       0.04 / 0.03 sd      3 / 6 ms     8 / 13 ms
1000    2.3 % / 2.4 %       0.02 / 0.02 sd      9 / 15 ms    14 / 29 ms
2000    1.8 % / 2.0 %       0.02 / 0.02 sd      36 / 45 ms   26 / 60 ms
======  ==================  ==================  ===========  ===================

(2 cores, both busy with another job; the detection's proposal density is O(N^2).)
"""

TIGHT_TRACE_M2 = 4.0
"""A belief with tr(cov) below this (m^2), and no distant minor mode, is tight."""

TIGHT_PROBABILITY = 0.999
"""is_tight: the chi-square ellipse (2 dof) of the moments that must hold ..."""
TIGHT_INSIDE = 0.99
"""... at least this much of the weight (a Gaussian would put 0.999 inside)."""
TIGHT_DISTINCT = 0.1
"""... and the weight must sit on at least this share of N distinct samples."""

IEKF_ITERATIONS = 8
"""Gauss-Newton steps of each kernel's pixel update (the importance weights correct the rest)."""

MOVE_STEPS = 2
"""Metropolis steps after each resampling."""

VIEW_CHUNK = 32
"""detectable_mass evaluates this many views at a time (C x N arrays stay in cache)."""

# (y or z, Q (gaussian) or None, c, h, pixel covariance (pixel; None: sigma^2 I))
Detection = Tuple[np.ndarray, Optional[np.ndarray], np.ndarray, float, Optional[np.ndarray]]
# (c, h, log a_0 or None, [(Detection, log a_j)]): a picture fused by associate()
Picture = Tuple[np.ndarray, float, Optional[float], List[Tuple[Detection, float]]]

BRANCH_MIN = 1e-6
"""associate() drops the branches (miss, detections) of smaller probability."""

KERNEL_WEIGHT_MIN = 1e-6
"""predictive(): kernels below this fraction of the largest weight do not open the gate."""

DEFENSIVE = 0.1
"""associate(): share of the proposal drawn from the prior and every detection of the history."""
DEFENSIVE_INFLATION = 4.0
"""associate(): a past detection's proposal component is N(y, DEFENSIVE_INFLATION Q)."""

REFINE_ESS = 0.05
"""associate(): below this share of N effective samples, population Monte Carlo passes ..."""
REFINE_SHRINK = 0.25
"""... each spreading its samples by this times their components' covariances ..."""
REFINE_PASSES = 3
"""... at most this many."""


class SampleBelief:
    """
    Weighted-sample belief of one static 2-D target (see the module docstring).

    :param x0: prior mean (2,).
    :param P0: prior covariance (2, 2), symmetric positive definite.
    :param sensor: the stereo rig (SensorConfig or StereoModel).
    :param mode: noise mode of the measurements, 'gaussian' or 'pixel'.
    :param n_samples: N, at least 10.
    :param seed: seed of the belief's own numpy Generator (None: not reproducible).
    :param dropout: probability in [0, 1] that a measurable target yields nothing.
    :param tight_trace: is_tight's bound on tr(cov) (m^2).
    :param bandwidth: factor on Silverman's bandwidth N^(-1/6); h must stay below 1.
    :param world: the World whose obstacles hide the target (every p_d takes the line of
        sight), or None for free space; a plain attribute, set when a map arrives.
    """

    def __init__(self, x0, P0, sensor, mode: str = 'gaussian',
                 n_samples: int = DEFAULT_N_SAMPLES, seed: int = 0, dropout: float = 0.0,
                 tight_trace: float = TIGHT_TRACE_M2, bandwidth: float = 1.0, world=None):
        self._x0 = check_vector('prior mean', x0)
        self._P0 = check_cov('prior covariance', P0)
        self.stereo = sensor if isinstance(sensor, StereoModel) else StereoModel(sensor)
        self.mode = check_mode(mode)
        self.dropout = check_dropout(dropout)
        if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) or \
                n_samples < 10:
            raise ValueError(f'n_samples must be an integer >= 10, got {n_samples!r}')
        tight_trace, bandwidth = _number('tight_trace', tight_trace), \
            _number('bandwidth', bandwidth)
        if not (math.isfinite(tight_trace) and tight_trace > 0.0):
            raise ValueError(f'tight_trace must be positive and finite, got {tight_trace!r}')
        self.n = int(n_samples)
        self.h = bandwidth * self.n ** (-1.0 / 6.0)  # h = (4 / (N (d + 2)))^(1 / (d + 4))
        if not 0.0 < self.h < 1.0:
            raise ValueError(f'bandwidth must give 0 < h = bandwidth N^(-1/6) < 1, got '
                             f'bandwidth {bandwidth!r} (h = {self.h!r})')
        self.tight_trace = float(tight_trace)
        self.world = world
        self._rng = np.random.default_rng(seed)
        L0 = np.linalg.cholesky(self._P0)
        self._x = self._x0 + self._rng.standard_normal((self.n, 2)) @ L0.T  # x ~ N(x0, P0)
        self._w = np.full(self.n, 1.0 / self.n)
        self._misses: List[Tuple[np.ndarray, float]] = []
        self._detections: List[Detection] = []
        self._pictures: List[Picture] = []
        self._log_z = 0.0  # log of the integral of pi (estimated)
        self.log_evidence = 0.0
        """log P(every miss so far): the sum of the log of each miss's probability."""
        self.component_ess = math.nan
        """ESS of the last detection's component weights: how many kernels carry it."""
        self.n_resampled = 0
        """Resample-moves so far."""
        self.acceptance = math.nan
        """Metropolis acceptance rate of the last resample-move."""

    # --- state ---------------------------------------------------------------------------
    @property
    def samples(self) -> np.ndarray:
        """Return a copy of the samples x_i (N, 2)."""
        return self._x.copy()

    @property
    def weights(self) -> np.ndarray:
        """Return a copy of the normalised weights w_i (N,)."""
        return self._w.copy()

    @property
    def ess(self) -> float:
        """Return the effective sample size 1 / sum w_i^2."""
        return 1.0 / float(self._w @ self._w)

    @property
    def mean(self) -> np.ndarray:
        """Return the weighted average of the samples (2,)."""
        return self._w @ self._x

    @property
    def cov(self) -> np.ndarray:
        """
        Return the weighted sample covariance C (2, 2) (unbiased, N / (N - 1) if uniform).

        The samples are weighted and moved to represent pi itself, so no kernel spread is
        added: the kernel mixture that detect builds has exactly this covariance.
        """
        return weighted_moments(self._x, self._w)[1]

    @property
    def searched_out(self) -> bool:
        """Return True once a miss was impossible under the belief (log_evidence = -inf)."""
        return self.log_evidence == -math.inf

    def is_tight(self) -> bool:
        """
        Return True if the belief can be handed over to a Gaussian filter.

        Requires tr(cov) < tight_trace and at least TIGHT_INSIDE (99 %) of the weight
        inside the TIGHT_PROBABILITY (99.9 %) chi-square ellipse of (mean, cov). The ellipse
        test rejects a distant minor mode, which a Gaussian of these moments would be
        over-confident about (and a filter's gate would then reject). A balanced two-lobe
        belief passes: its moments cover both lobes, so handing it over is honest. The
        weight must also sit on at least TIGHT_DISTINCT N distinct samples: a set that has
        collapsed onto a few points (one importance weight took nearly all, and the
        Metropolis moves were all refused) has a covariance of nothing but those points
        (seen on a close layout: an eigenvalue of 1e-20 m^2 handed over, NEES 1e22).
        """
        m, C = weighted_moments(self._x, self._w)
        if not float(np.trace(C)) < self.tight_trace:
            return False
        if len(np.unique(self._x[self._w > 0.0], axis=0)) < TIGHT_DISTINCT * self.n:
            return False
        try:
            d = np.linalg.solve(np.linalg.cholesky(C), (self._x - m).T)  # L^-1 (x - m)
        except np.linalg.LinAlgError:
            return False
        inside = np.sum(d * d, axis=0) <= chi2_gate(TIGHT_PROBABILITY)  # d^2 <= chi2
        return float(self._w @ inside) >= TIGHT_INSIDE

    def detectable_mass(self, centres, headings) -> np.ndarray:
        """
        Return sum_i w_i p_d(x_i | view) (C,) for views centres (C, 2), headings (C,).

        The probability that each view measures the target (VIEW_CHUNK views at a time).
        """
        centres = np.asarray(centres, dtype=float)
        headings = np.asarray(headings, dtype=float)
        if centres.ndim != 2 or centres.shape[1] != 2 or headings.shape != centres.shape[:1]:
            raise ValueError(f'centres (C, 2) and headings (C,) expected, got shapes '
                             f'{centres.shape} and {headings.shape}')
        out = np.empty(len(centres))
        for i in range(0, len(centres), VIEW_CHUNK):
            p_d = detection_probability(self.stereo, self._x, centres[i:i + VIEW_CHUNK],
                                        headings[i:i + VIEW_CHUNK], self.mode, self.dropout,
                                        world=self.world)
            out[i:i + VIEW_CHUNK] = p_d @ self._w  # sum_i w_i p_d(x_i)
        return out

    def log_target(self, x) -> np.ndarray:
        """Return log pi (M,) (module docstring, unnormalised) at points x (M, 2)."""
        x = np.asarray(x, dtype=float)
        out = gaussian_logpdf(x, self._x0, self._P0)
        with np.errstate(divide='ignore'):
            for centre, heading in self._misses:
                out = out + np.log1p(-detection_probability(
                    self.stereo, x, centre, heading, self.mode, self.dropout,
                    world=self.world))  # 1 - p_d
        for detection in self._detections:
            out = out + self._log_likelihood(x, *detection)
        for picture in self._pictures:
            out = out + self._log_picture(x, *picture)
        return out

    # --- crash-safe state (activeloc_ros.persistence) -------------------------------------
    def state(self) -> dict:
        """
        Return the belief's whole state as a JSON tree (restore() continues it exactly).

        Samples, weights and the misses' poses are base64 float64 arrays; the Generator's
        state is kept, so later draws are the ones the original would have made. NaN
        diagnostics (before any detection / resample-move) and log_evidence = -inf
        (searched out) are stored as null.
        """
        misses = self._misses
        return to_json({
            'type': 'samples', 'n': self.n, 'mode': self.mode, 'dropout': self.dropout,
            'h': self.h, 'tight_trace': self.tight_trace,
            'x0': self._x0.tolist(), 'P0': self._P0.tolist(), 'rng': rng_state(self._rng),
            'x': self._x, 'w': self._w,
            'miss_centres': np.array([c for c, _ in misses]).reshape(len(misses), 2),
            'miss_headings': np.array([h for _, h in misses], dtype=float),
            'detections': [_detection_tree(d) for d in self._detections],
            'pictures': [{'centre': c.tolist(), 'heading': h, 'log_a0': log_a0,
                          'detections': [dict(_detection_tree(d), log_a=log_a)
                                         for d, log_a in dets]}
                         for c, h, log_a0, dets in self._pictures],
            'log_z': self._log_z,
            'log_evidence': None if self.log_evidence == -math.inf else self.log_evidence,
            'component_ess': _or_none(self.component_ess), 'n_resampled': self.n_resampled,
            'acceptance': _or_none(self.acceptance),
        }, 'samples')

    def restore(self, state, where: str = 'samples') -> None:
        """
        Continue from `state` (of :meth:`state`), validated whole before anything changes.

        The belief must be configured as the one that wrote it (N, mode, dropout, h,
        tight_trace); raises StateError (a ValueError) naming the field otherwise, or for
        a malformed state (shapes, non-finite numbers, weights not normalised, a
        covariance not positive definite, a Generator state that is not PCG64's).
        """
        r = StateReader(state, where)
        r.same('type', 'samples', 'this belief (a sample set)')
        for key in ('n', 'mode', 'dropout', 'h', 'tight_trace'):
            r.same(key, getattr(self, key))
        x0, P0 = r.numbers('x0', (2,)), state_cov(r, 'P0')
        apply_rng = restore_rng(r, 'rng', self._rng)
        x, w = r.array('x', (self.n, 2)), r.array('w', (self.n,))
        if np.any(w < 0.0) or not abs(float(np.sum(w)) - 1.0) <= 1e-9:
            raise StateError(f'{r.path("w")}: weights must be >= 0 and sum to 1')
        centres = r.array('miss_centres', (None, 2))
        headings = r.array('miss_headings', (len(centres),))
        misses = [(c, float(h)) for c, h in zip(centres, headings)]
        detections = [self._read_detection(d) for d in r.readers('detections')]
        pictures = []
        for p in r.readers('pictures'):
            dets = [(self._read_detection(d), d.number('log_a'))
                    for d in p.readers('detections')]
            log_a0 = p.number('log_a0', optional=True)
            if log_a0 is None and not dets:
                raise StateError(f'{p.where}: a picture without any branch')
            pictures.append((p.numbers('centre', (2,)), p.number('heading'), log_a0, dets))
        log_z = r.number('log_z')
        log_evidence = r.number('log_evidence', optional=True)
        component_ess, acceptance = r.number('component_ess', optional=True), \
            r.number('acceptance', optional=True)
        n_resampled = r.integer('n_resampled', 0)
        apply_rng()
        self._x0, self._P0, self._x, self._w = x0, P0, x, w
        self._misses, self._detections, self._log_z = misses, detections, log_z
        self._pictures = pictures
        self.log_evidence = -math.inf if log_evidence is None else log_evidence
        self.component_ess = math.nan if component_ess is None else component_ess
        self.acceptance = math.nan if acceptance is None else acceptance
        self.n_resampled = n_resampled

    def _read_detection(self, d: StateReader) -> Detection:
        """Return a Detection of the state (of _detection_tree), checked against the mode."""
        Q, R = state_cov(d, 'Q', optional=True), state_cov(d, 'R', optional=True)
        if (Q is None) != (self.mode == 'pixel') or (R is not None and Q is not None):
            raise StateError(f'{d.where}: a {self.mode}-mode detection carries '
                             f'{"a Q and no R" if self.mode == "gaussian" else "no Q"}')
        return (d.numbers('meas', (2,)), Q, d.numbers('centre', (2,)), d.number('heading'), R)

    # --- updates -------------------------------------------------------------------------
    def miss(self, centre, heading) -> float:
        """
        Fuse an observation from (centre (2,), heading) that measured nothing.

        w_i <- w_i (1 - p_d(x_i)), normalised; log_evidence += log sum_i w_i (1 - p_d(x_i)).
        If that sum is 0 (every sample was surely detectable: the miss is impossible under
        the belief) the miss is not fused, the weights are kept and log_evidence becomes
        -inf (``searched_out``). Resample-moves when the ESS drops below N / 2.

        :return: the probability sum_i w_i (1 - p_d(x_i)) that the belief gave this miss.
        """
        centre, heading = _check_pose(centre, heading)
        p_d = detection_probability(self.stereo, self._x, centre, heading, self.mode,
                                    self.dropout, world=self.world)
        w = self._w * (1.0 - p_d)  # w (1 - p_d)
        total = float(np.sum(w))
        if not total > 0.0:
            self.log_evidence = -math.inf
            return 0.0
        self._w = w / total
        self.log_evidence += math.log(total)
        self._log_z += math.log(total)
        self._misses.append((centre, heading))
        self._resample_move()
        return total

    def detect(self, y, Q, centre, heading, pose_cov=None) -> float:
        """
        Fuse a measurement y (2,) with reported covariance Q (2, 2) from (centre, heading).

        gaussian: y ~ N(x, Q + J S J^T). pixel: z = pixels_from_point(y) ~ N(h(x),
        sigma^2 I + J_u S J_u^T); Q is checked but unused. S = `pose_cov` (3, 3), the rig
        pose covariance (None: the pose is exact, S = 0). See the module docstring for the
        update; resample-moves when the ESS is below N / 2.

        Raises ValueError (FilterInputError for malformed inputs), leaving the belief and
        its Generator unchanged, for a malformed or non-finite y, Q or pose, for y behind
        the camera, and when the measurement is impossible under the belief: every
        component likelihood is 0 (underflow is handled in log space), or pi is 0 at every
        proposed sample (none visible from the pose, or all where a miss would have seen).

        :return: log p(y | earlier observations), the importance-sampling estimate with the
            density l(y | x) 1[visible(x)] (pixel: the density of z in pixel space).
        """
        y = check_vector('measurement', y).copy()  # kept in the history: no aliasing
        Q = check_cov('measurement covariance', Q).copy()
        centre, heading = _check_pose(centre, heading)
        pose_cov = filter_pose_cov(pose_cov)
        detection, log_pdf, means, covs, _ = self._kernels(y, Q, centre, heading, pose_cov)
        with np.errstate(divide='ignore'):
            log_post = np.log(self._w) + log_pdf  # log w_i N(y; mu_i, S_i)
        log_norm = logsumexp(log_post)
        if not math.isfinite(log_norm):
            raise ValueError(f'measurement {y.tolist()} is impossible under the belief '
                             f'(every component likelihood is 0)')
        log_post -= log_norm
        post = np.exp(log_post)
        state = self._rng.bit_generator.state
        idx = systematic_resample(post, self.n, self._rng)
        L = chol2(covs)
        eps = self._rng.standard_normal((self.n, 2))
        x_new = means[idx] + np.einsum('...ij,...j->...i', L[idx] if L.ndim == 3 else L, eps)
        keep = log_post > -50.0  # components below e^-50 of the total change q by < 1e-20
        keep[idx] = True  # ... unless one was drawn
        log_q = mixture_logpdf(x_new, means[keep], covs[keep] if covs.ndim == 3 else covs,
                               log_post[keep])
        with np.errstate(invalid='ignore'):
            log_iw = self.log_target(x_new) + self._log_likelihood(x_new, *detection) - log_q
        log_iw[np.isnan(log_iw)] = -math.inf
        top = float(np.max(log_iw))
        if not math.isfinite(top):
            self._rng.bit_generator.state = state
            raise ValueError(f'measurement {y.tolist()} is impossible under the belief '
                             f'(the posterior is 0 at every proposed sample)')
        iw = np.exp(log_iw - top)  # pi(x_j) / q(x_j)
        log_z = top + math.log(float(np.mean(iw)))  # integral of pi = E_q[pi / q]
        log_lik = log_z - self._log_z
        self._x, self._w = x_new, iw / float(np.sum(iw))
        self._log_z = log_z
        self._detections.append(detection)
        self.component_ess = 1.0 / float(post @ post)
        self._resample_move()
        return log_lik

    # --- association (activeloc_ros.perception) ----------------------------------------
    def predictive(self, y, Q, centre, heading, pose_cov=None) -> Tuple[float, float]:
        """
        Return (log p(y), Mahalanobis^2) of a detection y (2,) before it is fused; no change.

        p(y) = sum_i w_i 1[visible(m_i)] N(meas; predicted_i, S_i), the density of a
        detection at y of the kernel mixture that :meth:`detect` builds, without the kernels
        whose Kalman step by y (mean m_i) ends where the picture cannot see: the integral
        of 1[visible(x)] l(y | x) over kernel i is where its step puts it (by y at close
        range, near its own mean where l is long along the ray). A belief across the view's
        edge or the sensor's range would otherwise claim a detection for its unseen part;
        the indicator at the samples instead drops kernels whose step lands in view, and
        made a search that a picture missed (P_D 0.03) jump 16 m onto a detection that was
        3 % likely to be its (close layout, one false detection per picture). As a density
        of the triangulated point y: in pixel mode the
        density of z times |det dz/dy| = f^2 b / Z^3 at y, so that beliefs of either mode
        and a clutter density per m^2 compare. Mahalanobis^2 is the least of the visible
        kernels carrying weight (w_i >= KERNEL_WEIGHT_MIN times the largest visible w_i; the
        largest of all may be out of view, leaving none): a detection is inside the
        gate when some part of the belief could have produced it. A point behind the
        camera, or a picture that sees no sample, gives (-inf, inf).
        """
        y = check_vector('measurement', y)
        Q = check_cov('measurement covariance', Q)
        centre, heading = _check_pose(centre, heading)
        pose_cov = filter_pose_cov(pose_cov)
        cam = world_to_camera(y, centre, heading)
        if not cam[1] > MIN_DEPTH_M:
            return -math.inf, math.inf
        _, log_pdf, means, _, maha = self._kernels(y, Q, centre, heading, pose_cov)
        log_w = self._log_seen_weights(means, centre, heading)
        log_p = logsumexp(log_w + log_pdf)  # log sum_i w_i 1[visible(m_i)] N_i
        if not math.isfinite(log_p):
            return -math.inf, math.inf
        if self.mode == 'pixel':  # p(y) = p(z) |det dz/dy|, |det dz/dy| = f^2 b / Z^3
            log_p += math.log(self.stereo.f ** 2 * self.stereo.b) - 3.0 * math.log(cam[1])
        carrying = log_w >= math.log(KERNEL_WEIGHT_MIN) + float(np.max(log_w))  # of the seen
        return log_p, float(np.min(maha[carrying]))

    def _log_seen_weights(self, means, centre, heading) -> np.ndarray:
        """Return log (w_i 1[visible(m_i)]) (N,), m_i (N, 2) the kernels' posterior means."""
        visible = detection_probability(self.stereo, means, centre, heading, 'gaussian',
                                        world=self.world) > 0.0
        return np.log(self._w, where=visible & (self._w > 0.0),
                      out=np.full(self.n, -math.inf))

    def associate(self, centre, heading, beta_miss: float, detections,
                  pose_cov=None) -> float:
        """
        Fuse a picture whose detections are this target's with probabilities beta (JPDA).

        `detections` is a list of (y (2,), Q (2, 2), beta_j); beta_miss + sum beta_j = 1 is
        the association's probability that the picture missed this target, or that
        detection j is its. The picture's likelihood of the target at x is the mixture

            L(x) = a_0 (1 - p_d(x)) + sum_j a_j 1[visible(x)] l(meas_j | x),

        a_0 = beta_0 / P(miss), a_j = beta_j / p(meas_j), with the belief's own P(miss) =
        sum_i w_i (1 - p_d(x_i)) and kernel predictive p(meas_j): the posterior's branches
        then carry beta_0 and beta_j. Branches below BRANCH_MIN are dropped; one branch
        left is :meth:`miss` or :meth:`detect`, bit for bit. Otherwise the proposal is the
        mixture of the branches (miss: the kernels N(mu_i, h^2 C) weighted w_i (1 - p_d);
        detection j: the kernels' Kalman steps), N samples from it are weighted by
        pi L / q, and the picture joins the history that :meth:`log_target` evaluates.

        Raises ValueError (FilterInputError for malformed inputs), leaving the belief
        unchanged, when no branch is possible under the belief.

        :return: log L's normaliser, the importance-sampling estimate of the picture's
            probability under the belief relative to the branches' (0 when exact).
        """
        centre, heading = _check_pose(centre, heading)
        pose_cov = filter_pose_cov(pose_cov)
        beta_miss = _number('beta_miss', beta_miss)
        checked = []
        for y, Q, beta in detections:
            checked.append((check_vector('measurement', y).copy(),
                            check_cov('measurement covariance', Q).copy(),
                            _number('beta', beta)))
        betas = np.array([beta_miss] + [b for _, _, b in checked])
        if not (np.all(np.isfinite(betas)) and np.all(betas >= 0.0) and betas.sum() > 0.0):
            raise FilterInputError(f'association probabilities must be finite, >= 0 and not '
                                   f'all zero, got {betas.tolist()}')
        betas = betas / betas.sum()
        p_d = detection_probability(self.stereo, self._x, centre, heading, self.mode,
                                    self.dropout, world=self.world)
        miss_w = self._w * (1.0 - p_d)  # w (1 - p_d)
        p_miss = float(np.sum(miss_w))
        use_miss = betas[0] >= BRANCH_MIN and p_miss > 0.0
        kept = [(k, item) for k, item in enumerate(checked) if betas[k + 1] >= BRANCH_MIN]
        if not use_miss and not kept:
            raise ValueError('no branch of the association is possible under the belief')
        if use_miss and not kept:
            return math.log(self.miss(centre, heading))
        if not use_miss and len(kept) == 1:
            y, Q, _ = kept[0][1]
            return self.detect(y, Q, centre, heading, pose_cov)
        mu, Sk = self._kernel_means()
        branches = []  # (log a, Detection or None)
        comp_means, comp_covs, comp_logw = [], [], []
        if use_miss:
            with np.errstate(divide='ignore'):
                log_mw = np.log(miss_w) - math.log(p_miss)
            branches.append((math.log(betas[0]) - math.log(p_miss), None))
            comp_means.append(mu)
            comp_covs.append(np.broadcast_to(Sk, (self.n, 2, 2)))
            comp_logw.append(math.log(betas[0]) + log_mw)
        for k, (y, Q, _) in kept:
            try:
                detection, log_pdf, means, covs, _ = self._kernels(y, Q, centre, heading,
                                                                   pose_cov)
            except FilterInputError:
                raise
            except ValueError:
                continue  # behind the camera: this detection cannot be the target's
            # the density predictive() gives the front end
            log_post = self._log_seen_weights(means, centre, heading) + log_pdf
            log_p = logsumexp(log_post)
            if not math.isfinite(log_p):
                continue
            log_beta = math.log(betas[k + 1])
            branches.append((log_beta - log_p, detection))
            comp_means.append(means)
            comp_covs.append(np.broadcast_to(covs, (self.n, 2, 2)))
            comp_logw.append(log_beta + log_post - log_p)
        if not branches:
            raise ValueError('no branch of the association is possible under the belief')
        log_q_w = np.concatenate(comp_logw)
        log_q_w -= logsumexp(log_q_w)
        d_means, d_covs = self._defensive_components(checked)
        log_q_w = np.concatenate([log_q_w + math.log1p(-DEFENSIVE), np.full(
            len(d_means), math.log(DEFENSIVE / len(d_means)))])
        means = np.concatenate(comp_means + [d_means])
        covs = np.concatenate(comp_covs + [d_covs])
        state = self._rng.bit_generator.state
        idx = systematic_resample(np.exp(log_q_w), self.n, self._rng)
        eps = self._rng.standard_normal((self.n, 2))
        x_new = means[idx] + np.einsum('nij,nj->ni', chol2(covs[idx]), eps)
        keep = log_q_w > -50.0
        keep[idx] = True
        log_q = mixture_logpdf(x_new, means[keep], covs[keep], log_q_w[keep])
        picture = (centre, heading, *self._picture_terms(branches))
        with np.errstate(invalid='ignore'):
            log_iw = self.log_target(x_new) + self._log_picture(x_new, *picture) - log_q
        log_iw[np.isnan(log_iw)] = -math.inf
        top = float(np.max(log_iw))
        if not math.isfinite(top):
            self._rng.bit_generator.state = state
            raise ValueError('the picture is impossible under the belief (the posterior is 0 '
                             'at every proposed sample)')
        iw = np.exp(log_iw - top)
        x_new, iw, top = self._refine(x_new, iw, top, covs[idx], picture)
        log_z = top + math.log(float(np.mean(iw)))  # integral of pi L = E_q[pi L / q]
        log_lik = log_z - self._log_z
        self._x, self._w = x_new, iw / float(np.sum(iw))
        self._log_z = log_z
        self._pictures.append(picture)
        q = np.exp(log_q_w)
        self.component_ess = 1.0 / float(q @ q)
        self._resample_move()
        return log_lik

    def _refine(self, x, iw, top, spread, picture):
        """
        Return (x, iw, top) of associate() after population Monte Carlo passes, if needed.

        While a few samples carry nearly all the weight (ESS below REFINE_ESS N: a
        defensive proposal found a narrow peak of pi L that the kernels had missed), N new
        samples are drawn around the weighted ones, each spread by REFINE_SHRINK times the
        covariance of the component it came from, and weighted by pi L / q' (q' that
        mixture): the peak then holds many samples. Without it the resample-move copied
        the one sample, refused every Metropolis step, and the belief handed a
        covariance of 1e-20 m^2 to its filter (seen on a close layout).
        """
        for _ in range(REFINE_PASSES):
            w = iw / float(np.sum(iw))
            if 1.0 / float(w @ w) >= REFINE_ESS * self.n:
                break
            spread = REFINE_SHRINK * spread
            src = w > 0.0
            idx = systematic_resample(w, self.n, self._rng)
            eps = self._rng.standard_normal((self.n, 2))
            x_next = x[idx] + np.einsum('nij,nj->ni', chol2(spread[idx]), eps)
            log_q = mixture_logpdf(x_next, x[src], spread[src], np.log(w[src]))
            with np.errstate(invalid='ignore'):
                log_iw = self.log_target(x_next) + self._log_picture(x_next, *picture) - \
                    log_q
            log_iw[np.isnan(log_iw)] = -math.inf
            top_next = float(np.max(log_iw))
            if not math.isfinite(top_next):
                break
            x, iw, top, spread = x_next, np.exp(log_iw - top_next), top_next, spread[idx]
        return x, iw, top

    def _defensive_components(self, checked):
        """
        Return the defensive part of associate()'s proposal: means (K, 2), covariances (K, 2, 2).

        The prior N(x0, P0) and N(y, DEFENSIVE_INFLATION Q) of every detection of the
        history's pictures and of this one. The branches' kernels sit where the samples
        are; when a run of clutter has drawn the samples away from the target, the
        posterior (which keeps every picture) still peaks where its own detections were,
        and no kernel proposes there again (seen on hex10 at one false detection per
        picture: log pi 27 higher at the truth than at the samples' mean, and 181 misses
        until the mission gave up on the target). These components propose there; the
        importance weights pi L / q keep the result exact.
        """
        points = [(y, Q) for y, Q, _ in checked]
        for _, _, _, dets in self._pictures:
            points += [self._detection_point(d) for d, _ in dets]
        means, covs = [self._x0], [self._P0]
        for y, Q in points:
            if Q is not None:
                means.append(y)
                covs.append(DEFENSIVE_INFLATION * Q)
        return np.array(means), np.array(covs)

    def _detection_point(self, d: Detection):
        """Return (y (2,), Q (2, 2), or None if it cannot be triangulated) of a kept detection."""
        meas, Q, centre, heading, _ = d
        if Q is not None:
            return meas, Q
        if not meas[0] - meas[1] > 0.0:
            return meas, None
        y = camera_to_world(self.stereo.triangulate(meas), centre, heading)
        return y, self.stereo.world_cov(y, centre, heading)

    @staticmethod
    def _picture_terms(branches):
        """Split branches [(log a, Detection or None)] into (log a_0 or None, [(det, log a)])."""
        log_a0 = next((a for a, d in branches if d is None), None)
        return log_a0, [(d, a) for a, d in branches if d is not None]

    def _log_picture(self, x, centre, heading, log_a0, detections) -> np.ndarray:
        """Return log L(x) (M,) of a picture fused by associate() (its docstring)."""
        terms = []
        if log_a0 is not None:
            with np.errstate(divide='ignore'):
                terms.append(log_a0 + np.log1p(-detection_probability(
                    self.stereo, x, centre, heading, self.mode, self.dropout,
                    world=self.world)))  # 1 - p_d
        for detection, log_a in detections:
            terms.append(log_a + self._log_likelihood(x, *detection))
        return np.logaddexp.reduce(np.stack(terms), axis=0)

    # --- internals -----------------------------------------------------------------------
    def _kernel_means(self):
        """Return the Liu-West kernel means mu (N, 2) and their covariance h^2 C (2, 2)."""
        m, C = weighted_moments(self._x, self._w)
        a = math.sqrt(1.0 - self.h ** 2)
        return a * self._x + (1.0 - a) * m, self.h ** 2 * C  # mu = a x + (1 - a) m

    def _kernels(self, y, Q, centre, heading, pose_cov):
        """
        Return the kernels' Kalman step by a checked detection y (gaussian) or its pixels.

        :return: (the detection as kept in the history, log N(meas; predicted, S_i) (N,)
            in measurement space (y, or z in pixel mode), posterior means (N, 2),
            covariances (2, 2) or (N, 2, 2), Mahalanobis^2 of each kernel's innovation (N,)).
        """
        mu, Sk = self._kernel_means()
        if self.mode == 'gaussian':
            if pose_cov is not None:
                Q = Q + pose_measurement_covariance(y, centre, pose_cov)  # Q + J S J^T
            log_pdf, means, covs = kalman_components(mu, Sk, y, Q)
            nu = y - mu
            maha = np.einsum('ni,ij,nj->n', nu, inv2(Sk + Q)[0], nu)  # nu^T S^-1 nu
            return (y, Q, centre, heading, None), log_pdf, means, covs, maha
        if not world_to_camera(y, centre, heading)[1] > MIN_DEPTH_M:
            raise ValueError(f'measurement {y.tolist()} is behind the camera of its '
                             f'rig pose')
        z = pixels_from_point(self.stereo, y, centre, heading)
        R = None
        if pose_cov is not None:  # R = sigma^2 I + J_u S J_u^T
            R = self.stereo.sigma ** 2 * np.eye(2) + pixel_pose_covariance(
                self.stereo, y, centre, heading, pose_cov)
        log_pdf, means, covs, maha = self._pixel_components(z, mu, Sk, centre, heading, R)
        return (z, None, centre, heading, R), log_pdf, means, covs, maha

    def _log_likelihood(self, x, meas, Q, centre, heading, R=None) -> np.ndarray:
        """
        Return log [l(meas | x) 1[visible(x)]] (M,) of one detection at points x (M, 2).

        Pixel mode: l = N(z; h(x), R), R = sigma^2 I if None.
        """
        visible = detection_probability(self.stereo, x, centre, heading, 'gaussian',
                                        world=self.world) > 0.0
        if Q is not None:
            out = gaussian_logpdf(x, meas, Q)  # N(y; x, Q)
        else:
            cam = world_to_camera(x, centre, heading)
            cam[:, 1] = np.where(visible, cam[:, 1], 1.0)
            r = meas - self.stereo.project(cam)  # z - h(x)
            if R is None:
                s2 = self.stereo.sigma ** 2
                out = -0.5 * np.sum(r * r, axis=1) / s2 - math.log(2.0 * math.pi * s2)
            else:
                out = gaussian_logpdf(r, np.zeros(2), R)  # N(z - h(x); 0, R)
        return np.where(visible, out, -math.inf)

    def _linearise(self, z, x, centre, heading, R_pix=None):
        """
        Return (y_eq (N, 2), R (N, 2, 2), log|det H| (N,)) of z linearised at x (N, 2).

        Linearised at x, z = h(x) + v, v ~ N(0, sigma^2 I), is the world-frame measurement
        y_eq = x + H^-1 (z - h(x)) with covariance R = sigma^2 H^-1 H^-T (with v ~ N(0,
        R_pix): R = H^-1 R_pix H^-T), and
        N(z; h(x) + H (mu - x), H S H^T + sigma^2 I) = N(y_eq; mu, S + R) / |det H|.
        Behind the camera (Z <= MIN_DEPTH_M) y_eq is nan.
        """
        cam = world_to_camera(x, centre, heading)
        front = cam[:, 1] > MIN_DEPTH_M
        Z = np.where(front, cam[:, 1], 1.0)
        uv = self.stereo.project(np.stack([cam[:, 0], Z], -1))  # u = f (X +- b/2) / Z
        f = self.stereo.f
        d = uv[:, 0] - uv[:, 1]
        # J_cam = (1/Z) [[f, -u_L], [f, -u_R]], J_cam^-1 = Z / (f d) [[-u_R, u_L], [-f, f]]
        j_inv = np.empty((len(x), 2, 2))
        j_inv[:, 0, 0], j_inv[:, 0, 1] = -uv[:, 1], uv[:, 0]
        j_inv[:, 1, 0], j_inv[:, 1, 1] = -f, f
        j_inv *= (Z / (f * d))[:, None, None]
        h_inv = rotation(heading) @ j_inv  # H = J_cam R^T  =>  H^-1 = R J_cam^-1
        y_eq = x + np.einsum('nij,nj->ni', h_inv, z - uv)  # x + H^-1 (z - h(x))
        y_eq[~front] = np.nan
        if R_pix is None:
            R = self.stereo.sigma ** 2 * h_inv @ np.swapaxes(h_inv, -1, -2)  # s^2 H^-1 H^-T
        else:
            R = h_inv @ R_pix @ np.swapaxes(h_inv, -1, -2)  # H^-1 R_pix H^-T
        log_jac = np.log(np.where(front, f * d / Z ** 2, 1.0))  # |det H| = f d / Z^2
        return y_eq, R, log_jac

    def _pixel_components(self, z, mu, Sk, centre, heading, R_pix=None):
        """
        Iterated-EKF update of the kernels N(mu_i, Sk) by pixels z (2,) (noise R_pix).

        Gauss-Newton: x <- mu + K (z - h(x) - H (mu - x)) with H at x, from x = mu, for
        IEKF_ITERATIONS steps (a step that leaves the front of the camera is not taken).
        Returns (log N(z; h(x) + H (mu - x), S) (N,), means (N, 2), covariances (N, 2, 2),
        Mahalanobis^2 of the innovations (N,)), linearised at the last x; kernels behind the
        camera get log weight -inf and Mahalanobis^2 inf.
        """
        x = mu
        for _ in range(IEKF_ITERATIONS):
            y_eq, R, _ = self._linearise(z, x, centre, heading, R_pix)
            _, x_next, _ = kalman_components(mu, Sk, y_eq, R)
            ok = np.all(np.isfinite(x_next), axis=1) & \
                (world_to_camera(x_next, centre, heading)[:, 1] > MIN_DEPTH_M)
            x = np.where(ok[:, None], x_next, x)
        y_eq, R, log_jac = self._linearise(z, x, centre, heading, R_pix)
        log_pdf, means, covs = kalman_components(mu, Sk, y_eq, R)
        nu = y_eq - mu
        with np.errstate(invalid='ignore'):
            maha = np.einsum('ni,nij,nj->n', nu, inv2(Sk + R)[0], nu)  # nu^T S^-1 nu
        return log_pdf - log_jac, means, covs, np.where(np.isnan(maha), math.inf, maha)

    def _resample_move(self) -> None:
        """Resample and move by Metropolis steps (module docstring) if the ESS < N / 2."""
        if self.ess >= 0.5 * self.n:
            return
        # proposal N(x, h^2 C); from the unweighted spread if a few samples carry it all
        _, C = weighted_moments(self._x, self._w if self.ess >= 10.0 else
                                np.full(self.n, 1.0 / self.n))
        L = self.h * chol2(C)
        x = self._x[systematic_resample(self._w, self.n, self._rng)]
        log_t = self.log_target(x)
        accepted = 0
        for _ in range(MOVE_STEPS):
            proposal = x + self._rng.standard_normal((self.n, 2)) @ L.T
            log_p = self.log_target(proposal)
            with np.errstate(divide='ignore', invalid='ignore'):
                accept = np.log(self._rng.random(self.n)) < log_p - log_t  # u < pi' / pi
            x[accept], log_t[accept] = proposal[accept], log_p[accept]
            accepted += int(np.sum(accept))
        self._x, self._w = x, np.full(self.n, 1.0 / self.n)
        self.n_resampled += 1
        self.acceptance = accepted / (MOVE_STEPS * self.n)


def _detection_tree(d: Detection) -> dict:
    """Return a Detection of the history as a JSON tree (read back by _read_detection)."""
    return {'meas': d[0].tolist(), 'Q': None if d[1] is None else d[1].tolist(),
            'centre': d[2].tolist(), 'heading': d[3], 'R': None if d[4] is None else d[4].tolist()}


def _check_pose(centre, heading):
    """Return (a copy of centre (2,), heading) as finite floats, or raise FilterInputError."""
    return check_vector('rig centre', centre).copy(), \
        float(check_vector('heading', [heading], 1)[0])


def _or_none(value: float) -> Optional[float]:
    """Return value, or None if it is NaN (a diagnostic not measured yet)."""
    return None if math.isnan(value) else value


def _number(name: str, value) -> float:
    """Return value as a float or raise ValueError naming it."""
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ValueError(f'{name} must be a number, got {value!r}') from None
