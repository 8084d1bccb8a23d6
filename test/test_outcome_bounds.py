"""
Bounds on the closed-loop outcome against what the policy predicts.

The prediction is the policy's own open-loop plan (``policy_reference.predicted_plan``):
targets at their prior means, covariances along the local trajectories, K_ij pictures per
visit. Its discounted return must be the file's value at start; the closed loop (direct
loop, real DP planner, truths drawn within 1.5 sigma of the priors, both noise modes) must
land within a band of its objective H and within a bound of its picture count in the
localization phase. The bands
were measured on other seeds than these (README, "Online execution"); each one-line planner
mutation of CONTRIBUTING.md breaks at least one of them.
"""

from activeloc_ros.direct_loop import draw_truths, run_mission
from activeloc_ros.planners.dp import DPPlanner
import numpy as np
from policy_reference import OnlineRule, predicted_plan, Recorder
import pytest

SEEDS = range(100, 108)

# (mission, noise): (band of the mean of H / predicted H, largest localization-phase
# pictures / predicted). Measured on seeds 200-215 (mean H ratio; largest picture ratio):
# paper_single 1.24, 2.0 / 1.33, 1.43; hex4 1.52, 0.53 / 1.55, 0.41; hex10 1.56, 0.43 /
# 1.60, 0.34; two_priors 1.06, 1.38 / 1.06, 1.38 (gaussian / pixel). Pictures of a sample
# belief (before hand-over) are not in the plan: its step waits while the belief is wide.
BOUNDS = {
    ('paper_single', 'gaussian'): ((0.9, 1.6), 2.5),
    ('paper_single', 'pixel'): ((0.9, 1.8), 2.0),
    ('hex4', 'gaussian'): ((1.2, 1.9), 1.0),
    ('hex4', 'pixel'): ((1.2, 1.9), 1.0),
    ('hex10', 'gaussian'): ((1.3, 1.8), 1.0),
    ('hex10', 'pixel'): ((1.3, 1.9), 1.0),
    ('two_priors', 'gaussian'): ((0.9, 1.3), 1.75),
    ('two_priors', 'pixel'): ((0.9, 1.3), 1.75),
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
        planner = Recorder(DPPlanner(policy))
        result = run_mission(mission, planner, seed=seed, noise=noise,
                             estimator='world' if noise == 'gaussian' else 'pixel',
                             truths=draw_truths(mission, seed))
        assert result.completed, f'seed {seed}: {result.done_reason}'
        assert all(t.status == 'localized' for t in result.targets), f'seed {seed}'
        ratios.append(result.objective_H / plan['H'])
        # fused pictures decided with the target's belief handed over to its filter
        taken.append(sum(1 for s in planner.steps if s['action'] is not None and s['fused']
                         and not s['searching'][s['action'].target]))
    mean = float(np.mean(ratios))
    print(f'{name} {noise}: H / predicted {mean:.3f} (seeds {min(ratios):.3f}-'
          f'{max(ratios):.3f}); pictures {min(taken)}-{max(taken)} of '
          f'{plan["observations"]} predicted')
    assert low <= mean <= high, f'mean H / predicted H = {mean:.3f}, not in [{low}, {high}]'
    assert max(taken) <= pictures * plan['observations'], (
        f'{max(taken)} pictures, predicted {plan["observations"]}')
