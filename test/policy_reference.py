"""
An independent reading of a policy file and of the online rule (not a test module).

Imports only the policy-file loader and numpy, and re-derives from the README's text what
the DP planner must do in the localization phase:

* Pi by enumerating C: every member's (lambda, alpha, theta) is decoded from its index
  (the layout of the set: index 1 + (l N_A + a) N_T + t), checked against the matrix in the
  file, and the member nearest the live covariance is found by a lexicographic minimum
  over all members (nearest lambda in L u {0}, then alpha, then theta in T u {pi});
* the local action at (nearest view of the robot to the grid re-centred on the live
  estimate, Pi of the live covariance);
* the global action at the matched step: the step of the current trajectory whose
  predicted covariance is nearest the live one (affine-invariant metric); k never goes
  back, after STUCK_LIMIT measurements at one step it moves on by one, and it waits while
  the target's belief is still a sample set;
* the start rule, and the entry view nearest the robot at a switch.

:class:`Recorder` wraps any planner and records what it was given and what it did, so a
mission of the direct loop can be replayed through :class:`OnlineRule`.
"""

import math

from activeloc_ros.solver.policy_file import load_policy
import numpy as np
import scipy.linalg

STUCK_LIMIT = 10  # README, "Online execution": pictures at one step before k moves on


def major_angle(P) -> tuple:
    """Return (lambda1, lambda2, theta) of a 2x2 PSD matrix; theta in [0, pi)."""
    w, vecs = np.linalg.eigh(np.asarray(P, dtype=float))
    lam2, lam1 = float(w[0]), float(w[1])
    if lam1 == lam2:
        return lam1, lam2, 0.0
    theta = math.atan2(vecs[1, 1], vecs[0, 1]) % math.pi
    return lam1, lam2, theta


class ReferenceProjection:
    """Pi onto the covariance set of one local problem, by enumerating its members."""

    def __init__(self, matrices, n_alpha: int, n_theta: int):
        matrices = np.asarray(matrices, dtype=float)
        n = matrices.shape[0] - 1
        c = np.arange(1, n + 1)
        self.l_idx = (c - 1) // (n_alpha * n_theta)
        self.a_idx = (c - 1) // n_theta % n_alpha
        self.t_idx = (c - 1) % n_theta
        # At theta = 0 the member is diag(lambda, alpha lambda): read the grids there.
        first = matrices[1 + (np.arange(self.l_idx.max() + 1) * n_alpha) * n_theta]
        self.lambdas = first[:, 0, 0]
        base = matrices[1 + np.arange(n_alpha) * n_theta]
        self.alphas = base[:, 1, 1] / base[:, 0, 0]
        self.thetas = math.pi * np.arange(n_theta) / n_theta  # eq. 9
        lam, alp, th = (self.lambdas[self.l_idx], self.alphas[self.a_idx],
                        self.thetas[self.t_idx])
        cos, sin = np.cos(th), np.sin(th)
        rebuilt = np.empty((n, 2, 2))
        rebuilt[:, 0, 0] = lam * cos ** 2 + alp * lam * sin ** 2
        rebuilt[:, 1, 1] = lam * sin ** 2 + alp * lam * cos ** 2
        rebuilt[:, 0, 1] = rebuilt[:, 1, 0] = (lam - alp * lam) * cos * sin
        scale = np.abs(matrices[1:]).max(axis=(1, 2), keepdims=True)
        if not np.allclose(rebuilt / scale, matrices[1:] / scale, rtol=0, atol=1e-9):
            raise AssertionError('covariance set in the file is not R diag(l, a l) R^T')
        if np.any(matrices[0] != 0.0):
            raise AssertionError('member 0 of the covariance set is not the zero matrix')
        self.matrices = matrices

    def __call__(self, P) -> int:
        """Return the index of Pi(P)."""
        lam1, lam2, theta = major_angle(P)
        alpha = lam2 / lam1 if lam1 > 0.0 else 1.0
        d_lam = np.abs(lam1 - self.lambdas[self.l_idx])
        if abs(lam1) < d_lam.min():
            return 0  # nearest lambda is 0: the zero matrix (ties go to L)
        d_alpha = np.abs(alpha - self.alphas[self.a_idx])
        d_theta = np.abs(theta - self.thetas[self.t_idx])
        # T u {pi} with pi -> 0: theta near pi is near member t = 0 (ties go to T).
        d_theta = np.where(self.t_idx == 0, np.minimum(d_theta, abs(math.pi - theta)),
                           d_theta)
        order = np.lexsort((np.arange(d_lam.size), d_theta, d_alpha, d_lam))
        return int(order[0]) + 1


class OnlineRule:
    """The DP planner's online rule, read from a policy file, as a state machine."""

    def __init__(self, policy_path, mission=None):
        policy = load_policy(policy_path, mission)
        self.mission = policy.mission
        a = policy.arrays
        self.a = a
        cs = self.mission.cov_space
        self.project = [ReferenceProjection(m, cs.n_alpha, cs.n_theta)
                        for m in a['covariances']]
        self.rho = self.mission.planner.rho
        self.gamma = self.mission.planner.gamma_global
        self.max_misses = self.mission.planner.max_misses
        self.n = self.mission.n_targets
        self.horizon = a['trajectory_view'].shape[-1] - 1
        self.v = (1 << self.n) - 1
        self.current = None  # (i, j)
        self.k = 0
        self.stuck = 0
        self.consecutive_misses = [0] * self.n
        self.outstanding_miss = [False] * self.n  # a miss since the target's last fusion

    # --- the policy's pieces -------------------------------------------------------------
    def views(self, i):
        """Return target i's grid (V, 2), relative to its centre."""
        return self.a['views'][self.a['target_local'][i]]

    def entry(self, i, centre, position) -> tuple:
        """Return (entry j, distance) of the entry view nearest `position`."""
        pts = np.asarray(centre) + self.views(i)[self.a['entry_views']]
        d = [math.dist(p, position) for p in pts]
        j = int(np.argmin(d))
        return j, d[j]

    def local(self, i, view, estimate) -> tuple:
        """Return (target, goal (2,)) of the local policy at (view, Pi(P))."""
        x, P = estimate
        g = self.a['target_local'][i]
        c = self.project[g](P)
        action = int(self.a['local_policy'][g, view, c])
        return i, np.asarray(x) + self.views(i)[action]

    def nearest_view(self, i, centre, position) -> int:
        """Return the view of target i's grid around `centre` nearest `position`."""
        pts = np.asarray(centre) + self.views(i)
        return int(np.argmin([math.dist(p, position) for p in pts]))

    def matched_step(self, i, j, P) -> int:
        """
        Return the step whose predicted covariance is nearest P.

        Nearest in the affine-invariant metric, sum ln^2 of the generalized eigenvalues of
        (P_k, P); the zero member only when Pi(P) is the zero member (then the first such
        step).
        """
        g = self.a['target_local'][i]
        members = self.a['trajectory_cov'][i, j]
        pred = self.a['covariances'][g][members]
        if self.project[g](P) == 0 and 0 in members:
            return int(list(members).index(0))
        err = []
        for Pk in pred:
            if not np.any(Pk):
                err.append(math.inf)
                continue
            mu = scipy.linalg.eigh(Pk, np.asarray(P, dtype=float), eigvals_only=True)
            err.append(float(np.sum(np.log(mu) ** 2)))
        return int(np.argmin(err))

    def best_switch(self, v, position, estimates, exclude) -> tuple:
        """Return (q, i', j*) of argmax_i' -rho d + gamma V(v, i', j*, 0)."""
        best = (-math.inf, None, None)
        for i2 in range(self.n):
            if i2 == exclude:
                continue
            j2, d = self.entry(i2, estimates[i2][0], position)
            q = -self.rho * d + self.gamma * self.a['global_value'][v, i2, j2, 0]
            if q > best[0]:
                best = (q, i2, j2)
        return best

    # --- one decision --------------------------------------------------------------------
    def expected(self, position, estimates, last_target, last_fused, searching=None,
                 failed=()):
        """
        Advance k as the planner must and return its expected action.

        :param searching: per target, True while its belief is a sample set (k waits).
        :param failed: targets the planner had given up by this decision.
        :return: None (mission complete), or (target, goal (2,)), or 'failed' when the
            current target was given up (the switch then follows the failure rule, which
            is not part of the localization phase).
        """
        if self.current is None:
            q, i2, _ = self.best_switch(self.v, position, estimates, exclude=-1)
            if i2 is None or q <= 0.0:
                return None
            j2, _ = self.entry(i2, estimates[i2][0], position)
            return self.local(i2, int(self.a['entry_views'][j2]), estimates[i2])
        i, j = self.current
        if self.consecutive_misses[i] >= self.max_misses or i in failed:
            return 'failed'
        if searching is not None and searching[i]:
            # README, "Online execution": while the belief is not tight, k does not advance
            self.stuck = 0
            return self._act(i, j, self.k, position, estimates)
        k = max(self.matched_step(i, j, estimates[i][1]), self.k)
        measured = last_target == i and last_fused
        if measured and k == self.k:
            self.stuck += 1
            if self.stuck >= STUCK_LIMIT:
                k, self.stuck = min(k + 1, self.horizon), 0
        elif k != self.k:
            self.stuck = 0
        self.k = k
        return self._act(i, j, k, position, estimates)

    def _act(self, i, j, k, position, estimates):
        u = int(self.a['global_policy'][self.v, i, j, k])
        if u == 0:
            return None
        if u == i + 1:
            return self.local(i, self.nearest_view(i, estimates[i][0], position), estimates[i])
        j2, _ = self.entry(u - 1, estimates[u - 1][0], position)
        return self.local(u - 1, int(self.a['entry_views'][j2]), estimates[u - 1])

    def follow(self, position, estimates, target, fused) -> None:
        """Take the planner's action (target, None = done) and its outcome as the truth."""
        if target is None:
            return
        if self.current is None or target != self.current[0]:
            if self.current is not None:
                self.v &= ~(1 << self.current[0])
            j, _ = self.entry(target, estimates[target][0], position)
            self.current = (target, j)
            self.k = 0
            self.stuck = 0
        if fused:
            self.consecutive_misses[target] = 0
            self.outstanding_miss[target] = False
        else:
            self.consecutive_misses[target] += 1
            self.outstanding_miss[target] = True


def predicted_plan(rule: OnlineRule, max_steps: int = 100000) -> dict:
    """
    Roll the global policy out open loop from the start, as the policy predicts it.

    Targets sit at their prior means, covariances follow the local trajectories, the robot
    visits every entry view (the planner may skip them, which only shortens its path).

    :return: {'H', 'distance', 'observations', 'traces' (M,), 'value'}: the predicted
        objective, distance, number of pictures, final traces, and the discounted return
        sum gamma^n r_n of the rollout (the plan's value at start, recomputed).
    """
    a, rho, gamma = rule.a, rule.rho, rule.gamma
    centres = a['target_centers']
    start = np.asarray(rule.mission.robot.start[:2], dtype=float)
    traces = [float(np.trace(t.prior_cov)) for t in rule.mission.targets]
    i, j = int(a['start_target']), int(a['start_entry'])
    v, k = (1 << rule.n) - 1, 0

    def at(i, j, k):
        g = a['target_local'][i]
        return (centres[i] + a['views'][g][a['trajectory_view'][i, j, k]],
                float(np.trace(a['covariances'][g][a['trajectory_cov'][i, j, k]])))

    pos, trace = at(i, j, 0)
    distance = math.dist(start, pos)
    value, discount = -rho * distance, gamma
    traces[i] = trace
    observations = 0
    for _ in range(max_steps):
        u = int(a['global_policy'][v, i, j, k])
        if u == 0:
            break
        if u == i + 1:
            k2 = min(k + 1, rule.horizon)
            pos2, trace2 = at(i, j, k2)
            d = math.dist(pos, pos2)
            reward = -rho * d
            if (v >> i) & 1:
                reward += (1.0 - rho) * math.sqrt(max(0.0, trace - trace2))
            traces[i] = trace2
            observations += 1
            pos, trace, k = pos2, trace2, k2
        else:
            v &= ~(1 << i)
            i = u - 1
            j, d = rule.entry(i, centres[i], pos)
            reward = -rho * d
            k = 0
            pos, trace = at(i, j, 0)
            traces[i] = min(traces[i], trace)
        distance += d
        value += discount * reward
        discount *= gamma
    else:
        raise AssertionError(f'the global policy did not stop within {max_steps} steps')
    h = (1.0 - rho) * sum(math.sqrt(t) for t in traces) + rho * distance
    return {'H': h, 'distance': distance, 'observations': observations,
            'traces': traces, 'value': value}


class Recorder:
    """
    Wrap a planner; record (position, estimates, action, fused) of every decision.

    Passed to the direct loop in place of the planner: every attribute the loop reads is
    the wrapped planner's.
    """

    def __init__(self, planner):
        self._planner = planner
        self.steps = []

    def __getattr__(self, name):
        return getattr(self._planner, name)

    def __setattr__(self, name, value):
        # The loop sets planner.search: it belongs to the wrapped planner.
        if name.startswith('_') or name == 'steps':
            object.__setattr__(self, name, value)
        else:
            setattr(self._planner, name, value)

    def next_action(self, robot_position, estimates, beliefs=None):
        """Record the inputs and the action of one decision."""
        copied = [(np.array(x, dtype=float), np.array(P, dtype=float)) for x, P in estimates]
        action = self._planner.next_action(robot_position, estimates, beliefs)
        searching = [b is not None for b in beliefs] if beliefs is not None else None
        failed = {i for i, t in enumerate(self._planner.targets) if t.status == 'failed'}
        self.steps.append({'position': np.array(robot_position, dtype=float),
                           'estimates': copied, 'action': action, 'fused': None,
                           'searching': searching, 'failed': failed})
        return action

    def report(self, measured):
        """Record the outcome of the last action."""
        self.steps[-1]['fused'] = bool(measured)
        self._planner.report(measured)


def conformance(rule: OnlineRule, steps) -> dict:
    """
    Replay recorded steps through `rule`; return the localization-phase mismatches.

    A step is checked when nothing missed since the last fusion: the start, or the step
    after a fused measurement, with no outstanding miss on the target the rule expects to
    observe. Other steps only keep the rule in step with the planner.

    :return: {'checked': n, 'unchecked': n, 'mismatches': [description, ...]}.
    """
    checked, unchecked, mismatches = 0, 0, []
    last_target, last_fused = None, True
    for n, step in enumerate(steps):
        action = step['action']
        expected = rule.expected(step['position'], step['estimates'], last_target,
                                 last_fused, step['searching'], step['failed'])
        target = None if action is None else action.target
        in_phase = last_fused and expected != 'failed' and not (
            expected is not None and rule.outstanding_miss[expected[0]])
        if in_phase:
            checked += 1
            if expected is None or action is None:
                if expected is not action:
                    mismatches.append(f'step {n}: expected {expected}, planner {action}')
            elif expected[0] != target or not np.allclose(expected[1], action.position,
                                                          rtol=0, atol=1e-9):
                mismatches.append(f'step {n}: expected target {expected[0]} at '
                                  f'{expected[1]}, planner target {target} at '
                                  f'{action.position} ({action.note})')
        else:
            unchecked += 1
        rule.follow(step['position'], step['estimates'], target, step['fused'])
        last_target, last_fused = target, step['fused']
    return {'checked': checked, 'unchecked': unchecked, 'mismatches': mismatches}


__all__ = ['OnlineRule', 'Recorder', 'ReferenceProjection', 'STUCK_LIMIT', 'conformance',
           'major_angle', 'predicted_plan']


class GlobalReference:
    """Global problem data rebuilt from the mission and the policy's local trajectories."""

    def __init__(self, policy):
        mission = policy.mission
        g = mission.grid
        self.m = mission.n_targets
        self.rho = mission.planner.rho
        self.gamma = mission.planner.gamma_global
        self.n_e = g.bearings
        offsets = [(k * g.radius_m / g.rings * math.cos(2.0 * math.pi * b / g.bearings),
                    k * g.radius_m / g.rings * math.sin(2.0 * math.pi * b / g.bearings))
                   for k in range(1, g.rings + 1) for b in range(g.bearings)]
        entry = [(g.rings - 1) * g.bearings + b for b in range(g.bearings)]
        centres = [tuple(map(float, t.prior_mean)) for t in mission.targets]
        # trace of R diag(lambda, alpha lambda) R^T = lambda (1 + alpha), from the model
        cfg = mission.cov_space
        beta = float(policy.arrays['local_beta'][0])
        traces = [0.0]
        for j_l in range(1, cfg.n_lambda + 1):
            lam = beta * math.exp(cfg.kappa_lambda * (j_l - cfg.n_lambda) / cfg.n_lambda)
            for j_a in range(1, cfg.n_alpha + 1):
                alp = math.exp(cfg.kappa_alpha * (j_a - cfg.n_alpha) / cfg.n_alpha)
                traces += [lam * (1.0 + alp)] * cfg.n_theta
        tv = policy.arrays['trajectory_view']
        tc = policy.arrays['trajectory_cov']
        self.K = tv.shape[-1] - 1
        self.pos = [[[(centres[i][0] + offsets[tv[i, j, k]][0],
                       centres[i][1] + offsets[tv[i, j, k]][1])
                      for k in range(self.K + 1)] for j in range(self.n_e)]
                    for i in range(self.m)]
        self.tr = [[[traces[tc[i, j, k]] for k in range(self.K + 1)] for j in range(self.n_e)]
                   for i in range(self.m)]
        self.entries = [[(centres[i][0] + offsets[entry[j]][0],
                          centres[i][1] + offsets[entry[j]][1]) for j in range(self.n_e)]
                        for i in range(self.m)]
        self.start = tuple(map(float, mission.robot.start))

    def nearest_entry(self, i, pos):
        """Return (j*, distance): nearest entry of target i, first index on ties."""
        best, best_d = 0, math.dist(pos, self.entries[i][0])
        for j in range(1, self.n_e):
            d = math.dist(pos, self.entries[i][j])
            if d < best_d:
                best, best_d = j, d
        return best, best_d

    def step_reward(self, i, j, k, is_open):
        """Reward of continuing from step k to k + 1 (eq. 17; zero at k = K)."""
        if k >= self.K:
            return 0.0
        move = math.dist(self.pos[i][j][k], self.pos[i][j][k + 1])
        gain = math.sqrt(max(0.0, self.tr[i][j][k] - self.tr[i][j][k + 1])) if is_open else 0
        return (1.0 - self.rho) * gain - self.rho * move
