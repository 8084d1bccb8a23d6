"""The equal-compute figure: what it plots, read from a bench planners report by hand."""

from activeloc_ros.bench.budget_figure import budget_figure, budget_series
import numpy as np
import pytest


def _result(kind, noise, mean, ci, budget=None):
    options = {} if budget is None else {'budget_s': budget}
    return {'kind': kind, 'planner': kind, 'noise': noise, 'options': options,
            'summary': {'objective_H': {'mean': mean, 'ci95': ci}}}


REPORT = {'mission': 'tiny', 'seeds': 3, 'layout': 'preset', 'results': [
    _result('dp', 'gaussian', 1.0, 0.1),
    _result('arvi', 'gaussian', 1.3, 0.2, budget=1.0),  # out of budget order on purpose
    _result('arvi', 'gaussian', 1.5, 0.3, budget=0.01),
    _result('greedy', 'gaussian', 1.7, 0.1),
    _result('arvi', 'pixel', 2.5, 0.4, budget=0.1),
    _result('dp', 'pixel', 2.0, 0.2)]}


def test_the_series_are_the_report_s_means_and_cis_by_budget():
    s = budget_series(REPORT, 'gaussian')
    assert s == {'budgets': [0.01, 1.0], 'arvi': [(1.5, 0.3), (1.3, 0.2)],
                 'dp': (1.0, 0.1), 'greedy': (1.7, 0.1)}
    p = budget_series(REPORT, 'pixel')
    assert p == {'budgets': [0.1], 'arvi': [(2.5, 0.4)], 'dp': (2.0, 0.2), 'greedy': None}


def test_a_report_without_arvi_is_refused_by_name():
    with pytest.raises(ValueError, match="'tiny' has no arvi result for noise 'pixel'"):
        budget_series({'mission': 'tiny', 'results': [_result('dp', 'pixel', 1.0, 0.1)]},
                      'pixel')


def test_the_figure_is_written_with_a_panel_per_noise(tmp_path):
    from matplotlib import image
    path = budget_figure(REPORT, tmp_path / 'budgets.png')
    picture = image.imread(path)
    assert picture.shape[1] > 1.8 * picture.shape[0]  # two panels side by side
    assert np.ptp(picture[..., :3]) > 0.5  # something drawn
