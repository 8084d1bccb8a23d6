"""
Planners from other packages: the entry-point group ``activeloc_ros.planners``.

The example package in ``test/example_planner`` (a planner of about 20 lines) is made
visible as an installed distribution would be: a ``*.dist-info`` folder with its
``entry_points.txt`` on sys.path, which importlib.metadata reads, and the module beside it.
Nothing is installed into the environment. Then make_planner builds it, bench planners runs
it and records it so that bench replay repeats it, and the planner node offers it.
"""

import json
import pathlib
import sys
import textwrap
import warnings

from activeloc_ros import cli
from activeloc_ros.bench import planners as bench_planners
from activeloc_ros.direct_loop import run_mission
from activeloc_ros.planners import registry
from activeloc_ros.planners.base import Planner
from activeloc_ros.planners.registry import available_planners, make_planner, PLANNERS
import pytest
from test_planners_arvi import tiny

EXAMPLE = pathlib.Path(__file__).resolve().parent / 'example_planner'


def _install(root: pathlib.Path, entries: str, name: str = 'example_planner') -> None:
    """Write the dist-info an installer would write for a package with these entry points."""
    info = root / f'{name}-0.1.0.dist-info'
    info.mkdir(parents=True)
    (info / 'METADATA').write_text(f'Metadata-Version: 2.1\nName: {name}\nVersion: 0.1.0\n')
    (info / 'entry_points.txt').write_text(textwrap.dedent(entries))


@pytest.fixture
def example(tmp_path, monkeypatch):
    """Make the example package visible to importlib.metadata and importable, one test."""
    _install(tmp_path / 'site', """\
        [activeloc_ros.planners]
        one_look = example_planner:make
        """)
    monkeypatch.syspath_prepend(str(EXAMPLE))
    monkeypatch.syspath_prepend(str(tmp_path / 'site'))
    yield
    sys.modules.pop('example_planner', None)


def test_an_entry_point_planner_is_offered_and_built(example):
    assert available_planners() == PLANNERS + ('one_look',)
    mission = tiny()
    planner = make_planner('one_look', mission, standoff_m=12.0, max_misses=7)
    assert isinstance(planner, Planner) and planner.name == 'one_look'
    assert (planner.standoff_m, planner.max_misses) == (12.0, 7)
    result = run_mission(mission, planner, seed=0)
    assert result.completed and result.planner == 'one_look'
    assert all(t.status == 'localized' for t in result.targets)


def test_without_the_package_the_name_is_unknown():
    assert 'one_look' not in available_planners()
    with pytest.raises(ValueError, match="got 'one_look'"):
        make_planner('one_look', tiny())


def test_a_built_in_name_is_reserved_and_a_factory_must_build_a_planner(tmp_path,
                                                                        monkeypatch):
    _install(tmp_path, """\
        [activeloc_ros.planners]
        greedy = rogue_planner:make
        not_a_planner = rogue_planner:make
        """, name='rogue')
    (tmp_path / 'rogue_planner.py').write_text(
        'def make(mission, policy=None, seed=0, **options):\n    return {}\n')
    monkeypatch.syspath_prepend(str(tmp_path))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        names = available_planners()
        assert names.count('greedy') == 1 and 'not_a_planner' in names
        assert any('reuses a built-in planner name' in str(w.message) for w in caught)
        assert type(make_planner('greedy', tiny())).__name__ == 'GreedyPlanner'
        with pytest.raises(TypeError, match="planner 'not_a_planner': .* returned dict"):
            make_planner('not_a_planner', tiny())
    sys.modules.pop('rogue_planner', None)


def test_bench_planners_runs_it_and_replay_repeats_it(example, tmp_path, capsys):
    path = tmp_path / 'tiny.yaml'
    path.write_text(tiny().canonical_yaml)
    out = tmp_path / 'out'
    assert cli.main(['bench', 'planners', str(path), '--seeds', '1', '--noise', 'gaussian',
                     '--planners', 'one_look,nearest', '-o', str(out)]) == 0
    report = json.loads((out / 'planners.json').read_text())
    assert [r['planner'] for r in report['results']] == ['one_look', 'nearest']
    lines = [json.loads(ln) for ln in (out / 'planners.jsonl').read_text().splitlines()]
    assert [ln['planner'] for ln in lines] == ['one_look', 'nearest']
    assert lines[0]['outcome']['planner'] == 'one_look' and lines[0]['expansions'] is None
    assert cli.main(['bench', 'replay', str(out / 'planners.jsonl')]) == 0
    assert 'every outcome is identical' in capsys.readouterr().out


def test_the_registry_reads_entry_points_when_asked(example):
    # read at call time, not at import: the example was added after registry was imported
    assert 'one_look' in registry.planner_entry_points()
    assert bench_planners.available_planners is available_planners


@pytest.mark.ros
def test_the_planner_node_offers_an_entry_point_planner(example, tmp_path):
    import mission_harness as h
    from activeloc_ros.nodes.planner_node import PlannerNode
    from rclpy.parameter import Parameter
    path = tmp_path / 'tiny.yaml'
    path.write_text(tiny().canonical_yaml)
    with h.fresh_context() as ctx:
        node = PlannerNode(context=ctx, parameter_overrides=[
            Parameter('mission', value=str(path)), Parameter('planner', value='one_look')])
        try:
            assert h.lifecycle_label(node) == 'active', node.configure_error
            assert node.run.planner.name == 'one_look'
            descriptor = node.describe_parameter('planner')
            assert "'one_look'" in descriptor.additional_constraints
            assert node.get_parameter('budget_s').value == 1.0
        finally:
            node.destroy_node()


def test_a_planner_without_a_view_grid_shows_none():
    from activeloc_ros.planners.base import Planner
    assert Planner(2).grid_positions(1, [0.0, 0.0]).shape == (0, 2)
