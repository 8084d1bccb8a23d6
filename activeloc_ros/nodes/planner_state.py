"""
The planner node's state file: what the mission has done survives a ``kill -9``.

With parameter ``state_file`` set, the planner writes (atomically,
:mod:`activeloc_ros.persistence`, kind ``planner``) its planner's state (per-target logs,
finished and failed targets, the current target and its step, the last action) and the
mission state of :class:`~activeloc_ros.nodes.planner_mission.MissionState` at every change
of phase: a goal decided (before it is published), an observation requested (before the
request), an outcome taken, the mission complete. On configure it restores them, so a
restarted planner goes on where it was:

* ``waiting``: it decides, with the planner as it was (the same decision as before);
* ``driving``: it sends the same goal again once it has a robot pose;
* ``observing``: it waits for the outcome of that picture: the kf's latched ``kf/status``
  says what the kf did with any event of the target newer than the one the request was made
  after, so an outcome the planner missed while it was down is not lost; without one, the
  request is repeated (a request lost while the sensor was down is repeated the same way);
* ``complete``: it stays complete.

What the planner re-learns from latched topics (robot pose, estimates, clouds) is not in the
file. A file that is corrupt, of another node or mission, or written with other planner
settings is refused with one error line naming the file and the reason, and the planner
starts fresh (the next write replaces it).
"""

from typing import Optional

from activeloc_ros.nodes.interface import PlannerState
from activeloc_ros.persistence import (
    PLANNER_KIND, planner_payload, read_state, restore_planner, StateError, StateReader,
    write_state,
)
import numpy as np

PHASES = tuple(p.value for p in PlannerState)


def mission_fields(state, request_stamp: int, searched: bool, estimate_stamps) -> dict:
    """Return the node's part of the payload: a MissionState and its observation."""
    goal_base = None
    if state.goal_base is not None:
        goal_base = {'position': [float(v) for v in state.goal_base[0]],
                     'yaw': float(state.goal_base[1])}
    return {
        'phase': str(state.phase), 'goal_base': goal_base,
        'goal_attempts': int(state.goal_attempts), 'decisions': int(state.decisions),
        'path': np.array(state.path, dtype=float).reshape(-1, 2),
        'outcomes': np.array(state.outcomes, dtype=np.int64),
        'latencies': np.array(state.latencies, dtype=float),
        'request_stamp': int(request_stamp), 'searched_at_request': bool(searched),
        # The newest estimate of each target this planner had: after a restart, an older
        # kf event (on the latched kf/status) is not taken for a new one.
        'estimate_stamps': np.array(estimate_stamps, dtype=np.int64),
    }


def _read_fields(reader: StateReader, has_last: bool, n_targets: int) -> dict:
    """
    Return the node fields of a payload, checked (StateError names what is wrong).

    :param has_last: the planner's part holds a last action (a goal to drive to or observe).
    :param n_targets: the mission's number of targets.
    """
    phase = reader.text('phase', PHASES)
    goal_base = None
    if not reader.is_null('goal_base'):
        sub = reader.sub('goal_base')
        goal_base = (sub.numbers('position', (2,)), sub.number('yaw'))
    fields = {
        'phase': PlannerState(phase), 'goal_base': goal_base,
        'goal_attempts': reader.integer('goal_attempts', 0),
        'decisions': reader.integer('decisions', 0),
        'path': reader.array('path', (None, 2)),
        'outcomes': reader.array('outcomes', (None,), dtype='int64'),
        'latencies': reader.array('latencies', (None,)),
        'request_stamp': reader.integer('request_stamp', -1),
        'searched_at_request': reader.flag('searched_at_request'),
        'estimate_stamps': reader.array('estimate_stamps', (n_targets,), dtype='int64'),
    }
    if len(fields['path']) != len(fields['outcomes']) and \
            len(fields['path']) != len(fields['outcomes']) + 1:
        raise StateError(f'{reader.where}: {len(fields["path"])} observation positions for '
                         f'{len(fields["outcomes"])} outcomes')
    if not np.all((fields['outcomes'] == 0) | (fields['outcomes'] == 1)):
        raise StateError(f'{reader.where}.outcomes: must be 0 or 1')
    moving = fields['phase'] in (PlannerState.DRIVING, PlannerState.OBSERVING)
    if moving and (goal_base is None or not has_last):
        raise StateError(f'{reader.where}: phase {phase!r} without a goal')
    return fields


def save(path: str, mission, planner, state, request_stamp: int, searched: bool,
         estimate_stamps) -> None:
    """Write the planner's state file (atomic)."""
    write_state(path, PLANNER_KIND, mission.sha256, planner_payload(
        planner, mission_fields(state, request_stamp, searched, estimate_stamps)))


def load(path: str, mission, planner) -> Optional[dict]:
    """
    Restore `planner` from the state file and return the node fields; None if no file.

    :raises StateFileError: the file is refused (the planner is then unchanged).
    """
    n_targets = len(planner.targets)
    return read_state(path, PLANNER_KIND, mission.sha256, restore=lambda payload: restore_planner(
        payload, planner, lambda node, has_last: _read_fields(node, has_last, n_targets)))
