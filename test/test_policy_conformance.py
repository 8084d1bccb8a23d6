"""
Policy conformance: in the localization phase every DP action is the policy's answer.

Missions run in the direct loop with the real DP planner; each decision is replayed through
``policy_reference.OnlineRule``, which reads the saved policy file with the loader and numpy
only, projects by enumerating C and applies the online rule as the README states it. Both
noise modes; several mission families (one target, a 4-target lattice, hex10, two targets
with different priors).
"""

from activeloc_ros.direct_loop import draw_truths, run_mission
from activeloc_ros.mission.config import load_mission
from activeloc_ros.planners.dp import DPPlanner
from activeloc_ros.solver.covspace import CovarianceSet
import numpy as np
from policy_reference import conformance, OnlineRule, Recorder, ReferenceProjection
import pytest

CASES = [('paper_single', 'gaussian', 'world', range(6)),
         ('paper_single', 'pixel', 'pixel', range(6)),
         ('hex4', 'gaussian', 'world', range(4)),
         ('hex4', 'pixel', 'pixel', range(4)),
         ('hex10', 'gaussian', 'world', range(2)),
         ('hex10', 'pixel', 'pixel', range(2)),
         ('two_priors', 'gaussian', 'world', range(4)),
         ('two_priors', 'pixel', 'pixel', range(4))]


@pytest.mark.parametrize('name, noise, estimator, seeds', CASES,
                         ids=[f'{c[0]}-{c[1]}' for c in CASES])
def test_every_localization_decision_is_the_policys_answer(policy_families, name, noise,
                                                           estimator, seeds):
    mission, policy, path = policy_families[name]
    checked, decisions = 0, 0
    for seed in seeds:
        planner = Recorder(DPPlanner(policy))
        result = run_mission(mission, planner, seed=seed, noise=noise, estimator=estimator,
                             truths=draw_truths(mission, seed))
        assert result.completed, f'seed {seed}: {result.done_reason}'
        report = conformance(OnlineRule(path, mission), planner.steps)
        assert not report['mismatches'], f'seed {seed}: ' + '; '.join(report['mismatches'][:3])
        checked += report['checked']
        decisions += len(planner.steps)
    print(f'{name} {noise}: {checked} of {decisions} decisions checked')
    # The check has teeth only if a good share of the decisions is in the localization
    # phase. Every decision after a miss is outside it (search views included), and pixel
    # noise misses about half of the outer-ring pictures: hex10 pixel checks about a third.
    assert checked >= 0.3 * decisions and checked >= 4 * len(seeds)


def test_the_entry_covariance_is_pi_of_the_prior(policy_families):
    for name, (mission, policy, path) in policy_families.items():
        rule = OnlineRule(path, mission)
        a = rule.a
        for i, target in enumerate(mission.targets):
            g = a['target_local'][i]
            c0 = rule.project[g](np.asarray(target.prior_cov))
            assert a['entry_cov'][i] == c0, f'{name} target {i}'
            # Every trajectory starts from Pi(prior) at its entry view.
            np.testing.assert_array_equal(a['trajectory_cov'][i, :, 0], c0)
            np.testing.assert_array_equal(a['trajectory_view'][i, :, 0], a['entry_views'])


def test_reference_projection_agrees_with_the_solver_on_random_covariances():
    # Two independent implementations of eq. 10 on the same set: enumeration here, the
    # solver's binary search in covspace.
    mission = load_mission('paper_single')
    cs = CovarianceSet(mission.cov_space, beta=37.0)
    ref = ReferenceProjection(cs.matrices, mission.cov_space.n_alpha,
                              mission.cov_space.n_theta)
    rng = np.random.default_rng(3)
    for _ in range(400):
        lam = np.exp(rng.uniform(np.log(1e-9), np.log(200.0), 2))
        th = rng.uniform(0.0, np.pi)
        R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        P = R @ np.diag(lam) @ R.T
        assert ref(P) == int(cs.project(P)), P
    assert ref(np.zeros((2, 2))) == 0
    assert ref(np.eye(2) * 1e-12) == 0
