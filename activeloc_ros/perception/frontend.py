"""
The stereo front end: a picture's detections in, every target's belief updated.

For one picture (the image detections of :mod:`.stereo_detections`, the rig pose it was
taken from and that pose's covariance) and the beliefs of all targets
(:class:`~activeloc_ros.estimation.target_belief.TargetBelief`):

1. Triangulate every detection with the stereo model: model columns, disparity d, the point
   y = c + R(h) [X, Z] and its first-order Q. A detection that is not finite or has d below
   d_min (the model measures nothing there) is *invalid*: reported, never fused.
2. Targets in view: P_D,i = E[p_d(x)] under target i's belief, at least P_D_MIN (and the
   requested target, whatever its P_D: the planner waits for its outcome).
3. Gate and score each pair: the density e_ij = (1 - dropout) p_i(y_j, visible) that
   target i yields detection j there, and Mahalanobis^2
   (:meth:`~activeloc_ros.estimation.target_belief.TargetBelief.detection_density`); outside
   the chi-square gate (``gate_probability``, 2 dof) the pair is impossible. Only the part
   of a belief the picture can see yields detections: scored with its whole predictive, a
   filter 43 m out, past the sensor's range (P_D 0.001), took a false detection along its
   ray with probability 0.72 (close layout, one false detection per picture) and drifted a
   metre sideways with a 3 cm standard deviation.
   The clutter density is kappa = clutter_rate / area of the measurable region, per m^2 as
   the predictive densities are.
4. Associate jointly (:mod:`.association`): ``jpda`` (default) gives each target the
   probability beta_ij that detection j is its and beta_i0 that it was missed; ``gnn`` the
   single most probable assignment. Measured in the README ("Detections, association and
   clutter"): a wide belief in clutter keeps both hypotheses under jpda, and gnn commits to
   the wrong one.
5. Update every target in view (``TargetBelief.associate``): a searching belief takes the
   mixture of the marginals, a tight one the branch of the most probable association event
   (gnn's) when that branch holds at least HARD_BRANCH (99 %) of its probability, else the
   moment match of its branches (the PDA filter's update). The event also labels each
   detection (a target, or clutter) and says whether the picture counts as a measurement
   of a target or a miss. A target in view without any detection gets a miss (negative
   information). Measured on 60 close layouts at one false detection per picture, against
   the most probable branch alone: 360 of 360 objects found against 359 (a filter that
   missed its object took a false detection at beta 0.53 and settled 0.7 m off, sure to
   1.4 cm, and that object was never found), decisions wrong against the followed objects
   1.1 % against 1.4 %. A tight belief whose most probable event is a miss while another
   target took a detection inside its gate is left as it was: the picture cannot tell its
   object's miss from its object's detection taken by that target, and when that target
   is a search sitting on its object (a search at P_D 0.996 took the detection at beta
   0.99), the miss moved the filter to E[x | miss], 1.8 m off the object it held. Measured
   on 60 close layouts at one false detection per picture: decisions wrong against the
   followed objects 77 -> 66 (10 layouts without clutter 5 -> 8, at five per picture 37 ->
   43: within the layouts' spread), H lower at all three rates.
6. Two targets are two objects: a tight belief in view whose estimate is, within the gate,
   the same point as another tight belief's (in view or not) re-opens its search from its
   prior, if its prior makes that point the less likely of the two
   (``TargetBelief.reopen``). Measured on close layouts: without it two estimates settled
   on one object and its neighbour was never found; compared with the targets in view only,
   a search that settled, out of the view of the object's holder, on an object another
   target held ended the mission there (54 m from its own object). A filter out of view
   whose estimate is the same point as a filter's in view, and whose prior names it less
   well, re-opens too (an outcome with ``in_view`` False): a search drawn onto an object
   by its history's detections became a filter on it while the object's holder was out of
   view, and the mission ended with two estimates on one object and another never found
   (close layout 111, one false detection per picture). The same holds before
   the search is tight: a search that takes a detection inside a filter's gate (beta at
   least RENAME_BETA), and whose prior makes the filter's estimate likelier than the
   filter's own prior does, re-opens that filter at once. Measured on 60 close layouts at
   one false detection per picture: decisions wrong against the followed objects 74 ->
   68 of about 6770 (31 of the 74 were a search and a filter on one object).
7. A tight belief whose misses refute it re-opens its search around itself
   (``TargetBelief.note_picture``: the sum of -log(1 - P_D) over its misses since its last
   detection reaches MISS_EVIDENCE_NATS); a picture where another target took a detection
   inside its gate is no evidence (rule 5). The detections a missing filter left to clutter
   count too: if the target is not where the filter says, one of them may be it, where its
   prior places it, which makes the picture 1 + sum_j N(y_j; x0, P0 + Q_j) / kappa times
   likelier than under the filter (``_log_elsewhere``). Measured on 60 close layouts at
   one false detection per picture: 4 missions changed, a filter re-opening 1-11 pictures
   sooner; decisions wrong against the followed objects 66 -> 61 (all in one layout), H
   0.549 -> 0.536. Why the rule: a filter sure of the wrong place calls its own target's
   detections clutter, so the filter's lock-out recovery (which counts gate rejections)
   never fires, and a filter at the sensor's range edge drifts away with every miss until
   it gates clutter (measured on a close layout at one false detection per picture: one
   target took 40 such pictures and failed).

A target that is not in view is not touched, but for rule 6's re-opening of a filter out of
view. The kf node and the direct loop run this same code, so a mission over DDS and in one
process agree.
"""

from dataclasses import dataclass, field
import math
from typing import List, NamedTuple, Optional, Sequence

from activeloc_ros.estimation.detection import measurable_area
from activeloc_ros.estimation.gaussian_sum import gaussian_logpdf
from activeloc_ros.estimation.kalman import chi2_gate
from activeloc_ros.estimation.stereo import camera_to_world, StereoModel
from activeloc_ros.estimation.target_belief import BeliefUpdate, FILTER, FUSED, NEGATIVE
from activeloc_ros.mission.model import SensorConfig
from activeloc_ros.perception.association import gnn, jpda
from activeloc_ros.perception.stereo_detections import CLUTTER, INVALID, StereoIntrinsics
import numpy as np

ASSOCIATIONS = ('jpda', 'gnn')

P_D_MIN = 1e-3
"""A target whose belief gives the picture a smaller detection probability is not in view."""

RENAME_BETA = 0.5
"""Rule 6 for a search: the least beta_ij with which it takes a filter's object's detection."""

CLUTTER_RATE_MIN = 1e-6
"""Floor of the clutter rate in the scores: a detection outside every gate is always clutter."""


@dataclass
class TargetOutcome:
    """
    What one picture did to one target in view.

    index: the target; p_detect: P_D,i; beta_miss and betas {detection: beta}: the
    association's probabilities; detection: the most probable branch's detection (None:
    the picture counted as a miss); update: the belief's BeliefUpdate; in_view: False for
    a target out of view whose filter rule 6 re-opened (a target in view holds its object).
    """

    index: int
    p_detect: float
    beta_miss: float
    betas: dict
    detection: Optional[int]
    update: BeliefUpdate
    in_view: bool = True

    @property
    def measured(self) -> bool:
        """Return True if the picture counts as a measurement of this target."""
        return self.update.result == FUSED


@dataclass
class PictureReport:
    """
    Outcome of one picture: the targets in view, and the label of every detection.

    labels (N,): a target index, CLUTTER or INVALID; points (N, 2): the triangulated points
    (nan where invalid); invalid: {detection: reason}; fallbacks: clusters associated by
    gnn because jpda had too many events.
    """

    targets: List[TargetOutcome]
    labels: np.ndarray
    points: np.ndarray
    invalid: dict = field(default_factory=dict)
    fallbacks: int = 0

    @property
    def n_clutter(self) -> int:
        """Return the number of detections labelled clutter."""
        return int(np.sum(self.labels == CLUTTER))

    @property
    def n_associated(self) -> int:
        """Return the number of detections labelled with a target."""
        return int(np.sum(self.labels >= 0))

    def outcome(self, index: int) -> Optional[TargetOutcome]:
        """Return the outcome of target `index`, or None if it was not in view."""
        return next((t for t in self.targets if t.index == index), None)


class _Scores(NamedTuple):
    """
    A picture scored against the beliefs (StereoFrontEnd._score).

    points (N, 2), covs (N, 2, 2), invalid {detection: reason}: the triangulation; valid:
    the other detections; in_view: the targets in view, p_detect their P_D; log_ratio
    (T, N): log e_ij / kappa (-inf outside the gate); log_miss (T,): log (1 - P_D); event
    (T, 1 + N): gnn's most probable association; labels (N,): the detections' labels in it.
    """

    points: np.ndarray
    covs: np.ndarray
    invalid: dict
    valid: List[int]
    in_view: List[int]
    p_detect: List[float]
    log_ratio: np.ndarray
    log_miss: np.ndarray
    event: np.ndarray
    labels: np.ndarray


def check_association(value) -> str:
    """Return value if it is one of ASSOCIATIONS, else raise ValueError naming it."""
    if value not in ASSOCIATIONS:
        raise ValueError(f"association must be one of {', '.join(ASSOCIATIONS)}, got "
                         f'{value!r}')
    return value


def check_clutter_rate(value) -> float:
    """Return the clutter rate as a float >= 0, else raise ValueError naming it."""
    try:
        rate = float(value)
    except (TypeError, ValueError):
        raise ValueError(f'clutter_rate must be a number >= 0, got {value!r}') from None
    if not (math.isfinite(rate) and rate >= 0.0):
        raise ValueError(f'clutter_rate must be a finite number >= 0, got {value!r}')
    return rate


class StereoFrontEnd:
    """
    Associate the detections of each picture to targets and update their beliefs.

    :param sensor: the mission's stereo rig (the model of Q, p_d and the gate).
    :param intrinsics: how the detections' image coordinates map to the model's columns;
        default: the sensor's (:meth:`StereoIntrinsics.from_sensor`).
    :param clutter_rate: the detector's mean number of false detections per picture.
    :param association: 'jpda' or 'gnn' (module docstring).
    :param gate_probability: chi-square (2 dof) probability of the gate.
    :param dropout: probability that a visible target yields nothing (as the beliefs').

    Obstacles: the front end computes no p_d of its own; P_D, the miss branch and the
    detections' visibility are the beliefs' (TargetBelief.detection_probability,
    associate), so each belief's ``world`` is the one source of the line of sight. Whoever
    holds the beliefs sets it (TargetBelief.world); the front end needs no world.
    """

    def __init__(self, sensor: SensorConfig, intrinsics: Optional[StereoIntrinsics] = None,
                 clutter_rate: float = 0.0, association: str = 'jpda',
                 gate_probability: float = 0.999, dropout: float = 0.0):
        self.stereo = StereoModel(sensor)
        self.intrinsics = StereoIntrinsics.from_sensor(sensor) if intrinsics is None \
            else intrinsics
        self.clutter_rate = check_clutter_rate(clutter_rate)
        self.association = check_association(association)
        self.gate = chi2_gate(gate_probability)
        self.dropout = float(dropout)
        self.area = measurable_area(self.stereo)

    @property
    def log_clutter_density(self) -> float:
        """Return log kappa, kappa = clutter_rate / measurable area (per m^2)."""
        return math.log(max(self.clutter_rate, CLUTTER_RATE_MIN) / self.area)

    def triangulate(self, detections, centre, heading):
        """
        Return (points (N, 2), covariances (N, 2, 2), {invalid detection: reason}).

        :param detections: (N, 3) image coordinates (u_L, v, u_R).
        """
        det = np.asarray(detections, dtype=float).reshape(-1, 3)
        columns = self.intrinsics.to_model(det)
        n = len(det)
        points, covs = np.full((n, 2), np.nan), np.full((n, 2, 2), np.nan)
        invalid = {}
        for j in range(n):
            if not np.all(np.isfinite(det[j])):
                invalid[j] = 'not finite'
                continue
            d = columns[j, 0] - columns[j, 1]
            if not d >= self.stereo.d_min:
                invalid[j] = (f'disparity {d:.4g} px below min_disparity_px '
                              f'{self.stereo.d_min:g}')
                continue
            cam = self.stereo.triangulate(columns[j])  # Z = f b / d, X = b (u_L + u_R) / 2d
            points[j] = camera_to_world(cam, centre, heading)
            covs[j] = self.stereo.world_cov(points[j], centre, heading)
        return points, covs, invalid

    def process(self, beliefs: Sequence, detections, centre, heading, pose_cov=None,
                requested: Optional[int] = None) -> PictureReport:
        """
        Fuse one picture into the beliefs (module docstring) and return what it did.

        :param beliefs: every target's TargetBelief, in mission order (updated in place).
        :param detections: (N, 3) image coordinates (u_L, v, u_R) of the picture.
        :param centre: the rig centre (2,) and heading of the picture; pose_cov its (3, 3)
            covariance over (c_x, c_y, h), or None (exact).
        :param requested: the target the picture was taken for (always updated), or None.
        """
        centre = np.asarray(centre, dtype=float)
        heading = float(heading)
        points, covs, invalid, valid, in_view, p_detect, log_ratio, log_miss, event, labels = \
            self._score(beliefs, detections, centre, heading, pose_cov, requested)
        beta, fallbacks = (event, 0) if self.association == 'gnn' else \
            jpda(log_ratio, log_miss)
        outcomes = []
        takers = [self._taker_in_gate(i, row, labels, log_ratio)
                  for row, i in enumerate(in_view)]  # rules 5 and 7: no evidence
        for row, i in enumerate(in_view):
            dets = [(j, beta[row, 1 + j]) for j in valid if beta[row, 1 + j] > 0.0]
            choice = int(np.argmax(event[row]))  # 0: missed, 1 + j: detection j
            taker = takers[row]
            if choice == 0 and taker is not None and beliefs[i].phase == FILTER:
                update = BeliefUpdate(NEGATIVE, f'target {taker} took the detection in its '
                                                f'gate: no evidence, the filter is left as it was')
            else:
                update = beliefs[i].associate(
                    centre, heading, float(beta[row, 0]),
                    [(points[j], covs[j], b) for j, b in dets], pose_cov,
                    choice=0 if choice == 0 else 1 + [j for j, _ in dets].index(choice - 1))
            detection = None if choice == 0 else choice - 1
            outcomes.append(TargetOutcome(i, float(p_detect[row]), float(beta[row, 0]),
                                          dict(dets), detection, update))
        for row_k, i in self._held_for_searches(beliefs, in_view, valid, labels, beta,
                                                log_ratio):
            k = in_view[row_k]
            outcomes[row_k].update = beliefs[k].reopen(
                f'target {i}, whose prior names its object better, took its detection')
        clutter = np.flatnonzero(labels == CLUTTER)  # rule 7's, the same for every target
        for row, outcome in enumerate(outcomes):
            belief = beliefs[outcome.index]
            duplicate = self._duplicate_of(beliefs, outcome.index)
            if duplicate is not None:
                outcome.update = belief.reopen(f'it sat on the object of target {duplicate}')
                continue
            if takers[row] is not None:
                continue  # no evidence: rule 5
            missed = outcome.detection is None
            lost = belief.note_picture(missed, outcome.p_detect, self._log_elsewhere(
                belief, points, covs, clutter) if missed and belief.phase == FILTER else 0.0)
            if lost is not None:
                outcome.update = lost
        for k, i in self._duplicates_out_of_view(beliefs, in_view):
            outcomes.append(TargetOutcome(
                k, beliefs[k].detection_probability(centre, heading), 1.0, {}, None,
                beliefs[k].reopen(f'it sat on the object of target {i}'), in_view=False))
        return PictureReport(outcomes, labels, points, invalid, fallbacks)

    def labels(self, beliefs: Sequence, detections, centre, heading,
               pose_cov=None) -> np.ndarray:
        """
        Return what the beliefs now name each detection of a picture (N,); no update.

        The most probable association event under the beliefs as they are (a target index,
        CLUTTER or INVALID): with the beliefs at the end of a mission, the labels of the
        whole mission's evidence (a smoother's), where :meth:`process` gave each picture
        the labels of the evidence before it.
        """
        return self._score(beliefs, detections, np.asarray(centre, dtype=float),
                           float(heading), pose_cov, None).labels

    def _score(self, beliefs, detections, centre, heading, pose_cov,
               requested) -> '_Scores':
        """Return steps 1-3 of the module docstring and the most probable event's labels."""
        points, covs, invalid = self.triangulate(detections, centre, heading)
        valid = [j for j in range(len(points)) if j not in invalid]
        in_view, p_detect = [], []
        for i, belief in enumerate(beliefs):
            p = belief.detection_probability(centre, heading)
            if p >= P_D_MIN or i == requested:
                in_view.append(i)
                p_detect.append(p)
        log_kappa = self.log_clutter_density
        log_ratio = np.full((len(in_view), len(points)), -math.inf)
        log_drop = math.log1p(-self.dropout) if self.dropout < 1.0 else -math.inf
        for row, i in enumerate(in_view):
            if p_detect[row] <= 0.0:
                continue
            log_seen = beliefs[i].log_seen_probability(centre, heading)  # the picture's
            for j in valid:
                log_p, m2 = beliefs[i].detection_density(points[j], covs[j], centre, heading,
                                                         pose_cov, log_seen)
                if m2 <= self.gate and math.isfinite(log_p):
                    log_ratio[row, j] = log_drop + log_p - log_kappa  # log e_ij / kappa_j
        with np.errstate(divide='ignore'):
            log_miss = np.log1p(-np.minimum(np.array(p_detect), 1.0))  # log (1 - P_D)
        event = gnn(log_ratio, log_miss)  # the most probable association: the labels
        labels = np.full(len(points), CLUTTER, dtype=int)
        labels[list(invalid)] = INVALID
        for row, i in enumerate(in_view):
            choice = int(np.argmax(event[row]))  # 0: missed, 1 + j: detection j
            if choice > 0:
                labels[choice - 1] = i
        return _Scores(points, covs, invalid, valid, in_view, p_detect, log_ratio, log_miss,
                       event, labels)

    def _log_elsewhere(self, belief, points, covs, clutter) -> float:
        """
        Return log(1 + sum_j N(y_j; x0, P0 + Q_j) / kappa) over the clutter-labelled j (rule 7).

        clutter: the indices of the picture's detections labelled clutter.

        What the detections a missing filter left to clutter add against it. The alternative
        to the filter is the target out of view (the miss's 1 / (1 - P_D),
        :meth:`TargetBelief.note_picture`'s) or at one of those detections, as its prior
        N(x0, P0) places it (its detection probability at a point it was seen at taken as
        1): that makes the picture 1 + sum_j N(y_j; x0, P0 + Q_j) / kappa times likelier
        than all of them clutter. That alternative is not one distribution: under a right
        filter its mean over the clutter is 1 + P_D,0 (P_D,0 the prior's share of the
        picture), so a right filter re-opens more often than the 10^-3 of the misses alone.
        The proper alternative, the target anywhere its prior allows ((1 - P_D,0) in place
        of the 1), re-opened wrong filters later, and measured worse (README).
        """
        x0, P0 = belief.prior
        if len(clutter) == 0:
            return 0.0
        log_n = [float(gaussian_logpdf(points[j], x0, P0 + covs[j])) for j in clutter]
        return float(np.logaddexp(0.0, np.logaddexp.reduce(log_n) - self.log_clutter_density))

    @staticmethod
    def _taker_in_gate(i: int, row: int, labels, log_ratio) -> Optional[int]:
        """Return another target the picture gave a detection inside target i's gate, or None."""
        for j in np.flatnonzero(np.isfinite(log_ratio[row])):
            if labels[j] not in (i, CLUTTER):
                return int(labels[j])
        return None

    @staticmethod
    def _held_for_searches(beliefs, in_view, valid, labels, beta, log_ratio):
        """
        Return [(row of filter k, search i)]: k holds the object search i took (rule 6).

        A searching target i that the most probable event gives detection j, with beta_ij >=
        RENAME_BETA, inside the gate of filter k, whose estimate i's prior makes likelier
        than k's prior does: by rule 6's naming that object is i's, and k re-opens now
        rather than once i is tight.
        """
        rows = {i: row for row, i in enumerate(in_view)}
        held = []
        for j in valid:
            i = int(labels[j])
            if i < 0 or beliefs[i].phase == FILTER or beta[rows[i], 1 + j] < RENAME_BETA:
                continue
            for row_k, k in enumerate(in_view):
                if beliefs[k].phase != FILTER or not np.isfinite(log_ratio[row_k, j]) or \
                        any(r == row_k for r, _ in held):
                    continue
                if prior_names(beliefs[i], beliefs[k], beliefs[k].x):
                    held.append((row_k, i))
        return held

    def _duplicate_of(self, beliefs, i: int) -> Optional[int]:
        """
        Return the target whose tight belief holds the same object as target i's, or None.

        Two filters whose estimates are the same point within the gate (x_i - x_k)^T (P_i +
        P_k)^-1 (x_i - x_k) <= gate hold one object, which two targets cannot be. The one
        whose prior makes that point less likely (log N(x; prior)) is the duplicate: only
        it is named here, so exactly one of the two re-opens.
        """
        if beliefs[i].phase != FILTER:
            return None
        # any filter, in view or not: a search can settle on an object held out of view
        for k in range(len(beliefs)):
            if k != i and self._same_object(beliefs[i], beliefs[k]) and \
                    prior_names(beliefs[k], beliefs[i], beliefs[i].x):
                return k
        return None

    def _duplicates_out_of_view(self, beliefs, in_view) -> List[tuple]:
        """
        Return [(k, i)]: filter k, out of view, holds the object of filter i, in view.

        Rule 6 the other way round: a search settles on an object (drawn there by its
        history's detections) while the filter that holds it, and that its prior names
        less well, is out of view. Checked only for the targets in view, that filter kept
        its estimate and the mission ended with two estimates on one object and another
        object never found (seen on a close layout at one false detection per picture).
        """
        done = set(in_view)  # in view: rule 6 itself; re-opened: once
        out = []
        for i in in_view:
            if beliefs[i].phase != FILTER:
                continue
            for k in range(len(beliefs)):
                if k not in done and self._same_object(beliefs[i], beliefs[k]) and \
                        prior_names(beliefs[i], beliefs[k], beliefs[k].x):
                    out.append((k, i))
                    done.add(k)
        return out

    def _same_object(self, a, b) -> bool:
        """Return True if a and b are filters whose estimates are one point within the gate."""
        if a.phase != FILTER or b.phase != FILTER:
            return False
        d = a.x - b.x
        return float(d @ np.linalg.solve(a.P + b.P, d)) <= self.gate  # d^T (P_a + P_b)^-1 d


def prior_log_density(belief, x) -> float:
    """
    Return log N(x; prior) of a target's prior (up to the common constant).

    How rule 6 names an object two targets hold: the one whose prior makes it likelier.
    """
    x0, P0 = belief.prior
    d = np.asarray(x, dtype=float) - x0
    return -0.5 * float(d @ np.linalg.solve(P0, d)) - 0.5 * math.log(np.linalg.det(P0))


def prior_names(a, b, x) -> bool:
    """Return True if target a's prior makes the point x likelier than target b's does."""
    return prior_log_density(a, x) > prior_log_density(b, x)
