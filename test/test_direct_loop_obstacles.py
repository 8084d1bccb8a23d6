"""
Missions among obstacles through the direct loop, checked by the exact reference.

hex10_warehouse end to end: every target localized, every goal standable, the driven path
clear of the inflated obstacles and every picture that measured its target in clear sight
of it, all by segment_reference (exact, Fractions, the map read from its PGM), not by the
package's ray caster.
"""

from activeloc_ros.direct_loop import draw_truths, run_mission
from activeloc_ros.mission.config import load_mission
from activeloc_ros.planners.registry import make_planner
from activeloc_ros.solver.precompute import precompute
import pytest
from segment_reference import cell_of, inflate, path_clear, read_trinary_map, segment_touches


@pytest.fixture(scope='module')
def warehouse():
    mission = load_mission('hex10_warehouse')
    ref = read_trinary_map(mission.map.path)
    inflated = inflate(ref['cells'], ref['shape'], mission.map.robot_radius_m,
                       ref['resolution'])
    return mission, precompute(mission, workers=1), ref, inflated


def check_mission(result, truths, ref, inflated):
    res, origin, shape = ref['resolution'], ref['origin'], ref['shape']
    assert path_clear(inflated, result.path, res, origin, shape=shape)
    assert len(result.pictures) == result.steps - result.unreachable
    for x, y, _, target, measured in result.pictures:
        assert not segment_touches(inflated, (x, y), (x, y), res, origin, shape=shape)
        if measured:
            truth = tuple(truths[target])
            assert not segment_touches(ref['cells'], (x, y), truth, res, origin, shape=shape,
                                       spared=cell_of(truth, res, origin))
    # the path really goes round: it is no straight line between its pictures
    assert len(result.path) > len(result.pictures) + 1


_RUNS = {}


def warehouse_run(warehouse, kind, seed, prepare=True):
    """Return (result, truths) of a hex10_warehouse mission (kept for the module)."""
    key = (kind, seed, prepare)
    if key not in _RUNS:
        mission, policy = warehouse[:2]
        truths = draw_truths(mission, seed, mode='full')
        planner = make_planner(kind, mission, policy, seed=seed)
        if not prepare:
            planner.prepare = lambda goal: None
        _RUNS[key] = run_mission(mission, planner, seed=seed, truths=truths), truths
    return _RUNS[key]


@pytest.mark.parametrize('kind,seed', [('dp', 0), ('dp', 3), ('greedy', 1)])
def test_a_warehouse_mission_localizes_every_target_and_obeys_the_walls(warehouse, kind, seed):
    mission, policy, ref, inflated = warehouse
    result, truths = warehouse_run(warehouse, kind, seed)
    assert [t.status for t in result.targets] == ['localized'] * mission.n_targets
    check_mission(result, truths, ref, inflated)
    # every target's final estimate within its 99.9 % ellipse, as in free space
    assert max(t.nees for t in result.targets) < 13.8


def test_the_same_mission_without_the_world_drives_through_walls(warehouse):
    mission, policy, ref, inflated = warehouse
    truths = draw_truths(mission, 0, mode='full')
    result = run_mission(mission, make_planner('dp', mission, policy), seed=0, truths=truths,
                         world=None)
    res, origin, shape = ref['resolution'], ref['origin'], ref['shape']
    # the check above would fail: a straight path crosses a rack (so it can fail)
    assert not path_clear(inflated, result.path, res, origin, shape=shape)


def test_the_trees_grown_while_driving_change_no_decision(warehouse):
    # Planner.prepare only fills the path cache: without it every decision is the same.
    with_prepare, _ = warehouse_run(warehouse, 'dp', 3)
    without, _ = warehouse_run(warehouse, 'dp', 3, prepare=False)
    assert len(with_prepare.prepare_seconds) == with_prepare.steps - with_prepare.unreachable + 1
    assert without.pictures == with_prepare.pictures
    assert without.path == with_prepare.path
    assert without.objective_H == with_prepare.objective_H
