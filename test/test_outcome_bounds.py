"""
Bounds on the closed-loop outcome against what the policy predicts.

The prediction is the policy's own open-loop plan (``policy_reference.predicted_plan``):
targets at their prior means, covariances along the local trajectories, K_ij pictures per
visit. Its discounted return must be the file's value at start; the closed loop (direct
loop, real DP planner, truths drawn within 1.5 sigma of the priors, both noise modes) must
land within a band of its objective H and within a bound of its picture count. The bands
were measured on other seeds than these (README, "Online execution"); each one-line planner
mutation of CONTRIBUTING.md breaks at least one of them.
"""

from activeloc_ros.direct_loop import draw_truths, run_mission
from activeloc_ros.planners.dp import DPPlanner
import numpy as np
from policy_reference import OnlineRule, predicted_plan
import pytest

SEEDS = range(100, 108)

# (mission, noise): (band of the mean of H / predicted H, largest pictures / predicted);
# at 1.25 the picture bound leaves room for misses that delay k (seen: 33 of 32, hex4 pixel).
BOUNDS = {
    ('paper_single', 'gaussian'): ((0.8, 1.5), 1.25),
    ('paper_single', 'pixel'): ((0.8, 1.7), 1.25),
    ('hex4', 'gaussian'): ((1.2, 1.9), 1.25),
    ('hex4', 'pixel'): ((1.2, 2.1), 1.25),
    ('hex10', 'gaussian'): ((1.3, 1.9), 1.25),
    ('hex10', 'pixel'): ((1.3, 2.0), 1.25),
    ('two_priors', 'gaussian'): ((0.9, 1.5), 1.25),
    ('two_priors', 'pixel'): ((0.9, 1.5), 1.25),
}


def test_the_value_at_start_is_the_return_of_the_policys_plan(policy_families):
    for name, (mission, policy, path) in policy_families.items():
        plan = predicted_plan(OnlineRule(path, mission))
        assert plan['value'] == pytest.approx(float(policy.arrays['value_at_start']),
                                              rel=1e-9), name
        assert plan['observations'] >= 1, name


@pytest.mark.parametrize('name, noise', sorted(BOUNDS),
                         ids=[f'{n}-{m}' for n, m in sorted(BOUNDS)])
def test_closed_loop_outcome_is_within_the_policys_prediction(policy_families, name, noise):
    mission, policy, path = policy_families[name]
    plan = predicted_plan(OnlineRule(path, mission))
    (low, high), pictures = BOUNDS[name, noise]
    ratios, taken = [], []
    for seed in SEEDS:
        result = run_mission(mission, DPPlanner(policy), seed=seed, noise=noise,
                             estimator='world' if noise == 'gaussian' else 'pixel',
                             truths=draw_truths(mission, seed))
        assert result.completed, f'seed {seed}: {result.done_reason}'
        assert all(t.status == 'localized' for t in result.targets), f'seed {seed}'
        ratios.append(result.objective_H / plan['H'])
        taken.append(sum(t.measurements for t in result.targets))
    mean = float(np.mean(ratios))
    print(f'{name} {noise}: H / predicted {mean:.3f} (seeds {min(ratios):.3f}-'
          f'{max(ratios):.3f}); pictures {min(taken)}-{max(taken)} of '
          f'{plan["observations"]} predicted')
    assert low <= mean <= high, f'mean H / predicted H = {mean:.3f}, not in [{low}, {high}]'
    assert max(taken) <= pictures * plan['observations'], (
        f'{max(taken)} pictures, predicted {plan["observations"]}')
