"""
`activeloc bench gap`: checked against independent computations.

A window that covers the whole mission is the exact DP, so its plan must be exact's to the
bit (gap exactly 0, decisions identical) in the model and in closed loop; the model value
and H of each plan are recomputed by plain loops from the policy arrays along the legs the
plan took (and the exact plan's against a brute-force search over every plan); a row's H
is a direct-loop run of its own; and the summary's statistics come again from the rows.
"""

import itertools
import json
import math

import activeloc_ros as al
from activeloc_ros.bench import gap
from activeloc_ros.cli import main as cli_main
from activeloc_ros.mission.scenarios import make_hex_mission
import numpy as np
import pytest
from scipy import stats
from tiny_missions import ISO, tiny

FOUR = [[0.0, 0.0], [70.0, 10.0], [30.0, -90.0], [150.0, 40.0]]
FOUR_COVS = [ISO, [[10.0, 0.0], [0.0, 10.0]], [[300.0, 50.0], [50.0, 40.0]], ISO]


class Plain:
    """A policy's trajectories by plain loops (lists of tuples and floats)."""

    def __init__(self, policy):
        a = policy.arrays
        views = a['views'][0].tolist()
        traces = [c[0][0] + c[1][1] for c in a['covariances'][0].tolist()]
        centres = [tuple(map(float, t.prior_mean)) for t in policy.mission.targets]
        tv, tc = a['trajectory_view'].tolist(), a['trajectory_cov'].tolist()
        self.m, self.n_e, self.n_k = len(tv), len(tv[0]), len(tv[0][0])
        self.pos = [[[(centres[i][0] + views[tv[i][j][k]][0],
                       centres[i][1] + views[tv[i][j][k]][1]) for k in range(self.n_k)]
                     for j in range(self.n_e)] for i in range(self.m)]
        self.tr = [[[traces[tc[i][j][k]] for k in range(self.n_k)] for j in range(self.n_e)]
                   for i in range(self.m)]
        self.entries = [[(centres[i][0] + views[e][0], centres[i][1] + views[e][1])
                         for e in a['entry_views'].tolist()] for i in range(self.m)]

    def nearest_entry(self, i, pos):
        d = [math.dist(pos, e) for e in self.entries[i]]
        return d.index(min(d)), min(d)

    def follow(self, legs, start, rho, gamma):
        """Return (value, H) of a plan's legs [(target, entry, steps, d)], scored with rho."""
        value, t, pos, distance = 0.0, 0, tuple(start), 0.0
        final = [self.tr[i][0][0] for i in range(self.m)]
        for i, j, steps, d in legs:
            j_near, d_near = self.nearest_entry(i, pos)
            assert (j, d) == (j_near, pytest.approx(d_near, rel=1e-12))
            value += gamma ** t * (-rho * d_near)
            distance += d_near
            t += 1
            for k in range(steps):
                step = math.dist(self.pos[i][j][k], self.pos[i][j][k + 1])
                drop = math.sqrt(max(0.0, self.tr[i][j][k] - self.tr[i][j][k + 1]))
                value += gamma ** t * ((1.0 - rho) * drop - rho * step)
                distance += step
                t += 1
            final[i] = self.tr[i][j][steps]
            pos = self.pos[i][j][steps]
        h = (1.0 - rho) * sum(math.sqrt(max(0.0, x)) for x in final) + rho * distance
        return value, h

    def best_value(self, start, rho, gamma):
        """Return the most any plan gets: every order of distinct targets, every stop."""
        best = 0.0
        for n in range(1, self.m + 1):
            for order in itertools.permutations(range(self.m), n):
                best = max(best, self._best_along(order, tuple(start), 0, 0.0, rho, gamma))
        return best

    def _best_along(self, order, pos, t, total, rho, gamma):
        i = order[0]
        j, d = self.nearest_entry(i, pos)
        total += gamma ** t * (-rho * d)
        t += 1
        best = -math.inf
        for k in range(self.n_k):
            if k > 0:
                a, b = self.pos[i][j][k - 1], self.pos[i][j][k]
                drop = math.sqrt(max(0.0, self.tr[i][j][k - 1] - self.tr[i][j][k]))
                total += gamma ** t * ((1.0 - rho) * drop - rho * math.dist(a, b))
                t += 1
            here = total if len(order) == 1 else \
                self._best_along(order[1:], self.pos[i][j][k], t, total, rho, gamma)
            best = max(best, here)
        return best


@pytest.mark.parametrize('rho', [0.01, 0.05])
def test_each_plan_followed_in_the_model_is_a_plain_loop_over_its_legs(rho):
    mission = tiny(FOUR, FOUR_COVS, rho=rho, name=f'gap_tiny_{rho}')
    plans = gap.solve_plans(mission, 2, 0.05)
    model = gap.model_plans(mission, plans, 2)
    start, gamma = mission.robot.start, mission.planner.gamma_global
    for name, plan in model.items():
        assert len(plan['legs']) >= 1 and [leg[0] for leg in plan['legs']] == plan['order']
        value, h = Plain(plans[name]).follow(plan['legs'], start, rho, gamma)
        assert plan['value'] == pytest.approx(value, rel=1e-12, abs=1e-12), name
        assert plan['objective'] == pytest.approx(h, rel=1e-12), name
    # The exact plan is the best of every plan (brute force), and worth its value at start;
    # the others, scored with the mission's rho, are worth no more.
    best = Plain(plans['exact']).best_value(start, rho, gamma)
    assert model['exact']['value'] == pytest.approx(best, rel=1e-12)
    assert model['exact']['value'] == pytest.approx(plans['exact'].stats['value_at_start'],
                                                    rel=1e-12)
    for name in ('approx', 'control'):
        assert model[name]['value'] <= model['exact']['value'] + 1e-12


def test_the_control_is_the_exact_dp_with_rho_scaled():
    mission = tiny(FOUR, FOUR_COVS, name='gap_ctl')
    control = gap.perturbed(mission, 1e-3)
    assert control.planner.rho == mission.planner.rho * (1.0 + 1e-3)
    for a, b in zip(control.targets, mission.targets):
        np.testing.assert_array_equal(a.prior_mean, b.prior_mean)
        np.testing.assert_array_equal(a.prior_cov, b.prior_cov)
    with pytest.raises(ValueError, match='rho'):
        gap.perturbed(tiny(FOUR, FOUR_COVS, rho=1.0, name='gap_one'), 1e-3)


def test_a_window_covering_the_mission_is_the_exact_plan():
    report = gap.run(hex_ms=[3], random_ms=[4], seeds=1, noises=['gaussian', 'pixel'],
                     window=4, control=None, cap=False, progress=False)
    assert len(report['rows']) == 4 and len(report['models']) == 2
    for model in report['models']:
        assert model['W'] == 4
        assert model['approx_model_gap_pct'] == 0.0
        assert model['approx_model_value_loss_pct'] == 0.0
        assert model['approx_model_identical']
    for row in report['rows']:
        assert row['approx_gap_pct'] == 0.0 and row['approx_H'] == row['exact_H']
        assert row['approx_identical']
    for noise, plans in report['summary']['closed_loop'].items():
        s = plans['approx']
        assert s['mean_gap_pct'] == 0.0 and s['worst_gap_pct'] == 0.0
        assert s['identical_share'] == 1.0 and s['differing']['missions'] == 0


def test_the_window_is_smaller_than_the_mission():
    assert [gap.window_for(m) for m in (2, 5, 8, 9, 14)] == [1, 4, 7, 8, 8]
    assert gap.window_for(5, 3) == 3 and gap.window_for(5, 8, cap=False) == 8
    for bad in (1, 17, 2.0, True):
        with pytest.raises(ValueError, match='M must be'):
            gap.check_m(bad)


@pytest.fixture(scope='module')
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp('gap')
    assert cli_main(['bench', 'gap', '--quick', '--control', '0.05', '--out', str(out)]) == 0
    rows = [json.loads(line) for line in (out / 'gap.jsonl').read_text().splitlines()]
    report = json.loads((out / 'gap.json').read_text())
    return out, rows, report


def test_bench_gap_writes_one_line_per_mission(quick):
    out, rows, report = quick
    hex_ms, random_ms, seeds = gap.QUICK['hex'], gap.QUICK['random'], gap.QUICK['seeds']
    assert len(rows) == 2 * seeds * (len(hex_ms) + len(random_ms))
    assert len(report['models']) == len(hex_ms) + seeds * len(random_ms)
    assert (out / 'gap.md').read_text().startswith('hex M = 3..4, random M = 4')
    keys = {(r['mission'], r['seed'], r['noise']) for r in rows}
    assert len(keys) == len(rows)
    for r in rows:
        assert r['W'] == min(8, r['M'] - 1)
        assert r['approx_localized'] <= r['targets'] == r['M']
        for plan in ('approx', 'control'):
            assert r[f'{plan}_gap_pct'] == pytest.approx(
                100.0 * (r[f'{plan}_H'] / r['exact_H'] - 1.0), rel=1e-12, abs=1e-12)
            if r[f'{plan}_identical']:
                assert r[f'{plan}_H'] == r['exact_H']


def test_a_rows_closed_loop_is_the_direct_loop_run_by_itself(quick):
    _, rows, _ = quick
    row = next(r for r in rows if r['mission'] == 'hex4' and r['seed'] == 1
               and r['noise'] == 'pixel')
    mission = make_hex_mission(4)
    truths = al.draw_truths(mission, 1, mode='full')
    for plan, policy in (('exact', al.precompute(mission, global_mode='exact')),
                         ('approx', al.precompute(mission, global_mode='approx', window=3))):
        result = al.run_mission(mission, al.make_planner('dp', mission, policy), seed=1,
                                noise='pixel', truths=truths, estimator='pixel')
        assert row[f'{plan}_H'] == result.objective_H
        assert row[f'{plan}_pictures'] == len(result.pictures)


def test_the_summary_is_the_rows_statistics(quick):
    _, rows, report = quick
    for noise, plans in report['summary']['closed_loop'].items():
        sel = [r for r in rows if r['noise'] == noise]
        for plan, s in plans.items():
            gaps = np.array([r[f'{plan}_gap_pct'] for r in sel])
            n = gaps.size
            half = stats.t.ppf(0.975, n - 1) * gaps.std(ddof=1) / math.sqrt(n)
            assert s['missions'] == n
            assert s['mean_gap_pct'] == pytest.approx(gaps.mean(), abs=1e-12)
            assert s['ci95_pct'] == pytest.approx(half, rel=1e-9, abs=1e-12)
            summed = 100.0 * (sum(r[f'{plan}_H'] for r in sel)
                              / sum(r['exact_H'] for r in sel) - 1.0)
            assert s['summed_gap_pct'] == pytest.approx(summed, abs=1e-12)
            worst = sel[int(np.argmax(gaps))]
            assert s['worst_gap_pct'] == gaps.max()
            assert s['worst_mission'] == {'mission': worst['mission'], 'seed': worst['seed']}
            same = [r[f'{plan}_identical'] for r in sel]
            assert s['identical_share'] == sum(same) / n
            assert s['differing']['missions'] == n - sum(same)
            assert s['all_localized'][plan] == sum(r[f'{plan}_localized'] == r['targets']
                                                   for r in sel)
    for plan, s in report['summary']['model'].items():
        gaps = [m[f'{plan}_model_gap_pct'] for m in report['models']]
        assert s['mean_gap_pct'] == pytest.approx(sum(gaps) / len(gaps), abs=1e-12)
        assert s['worst_gap_pct'] == max(gaps)


@pytest.mark.parametrize('argv, word', [
    (['--hex', '1'], '--hex'), (['--random', '17'], '--random'),
    (['--hex', 'none', '--random', 'none'], 'no missions'), (['--control', '1.5'], '--control'),
    (['--window', '0'], '--window'), (['--seeds', '0'], '--seeds'),
])
def test_bench_gap_refuses_bad_options_naming_them(argv, word, capsys, tmp_path):
    assert cli_main(['bench', 'gap', *argv, '--out', str(tmp_path)]) == 2
    assert word in capsys.readouterr().err
