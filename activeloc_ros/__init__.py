"""
Active localization of static targets with a mobile stereo camera, for ROS 2.

The stable Python API, for scripting missions and benchmarks without ROS (importing it never
imports rclpy)::

    import activeloc_ros as al
    mission = al.load_mission('hex10')
    policy = al.cached_policy(mission)
    result = al.run_mission(mission, al.make_planner('dp', mission, policy), seed=1,
                            truths=al.draw_truths(mission, seed=1))
    print(result.objective_H, [t.status for t in result.targets])

Everything else in the package is internal and may change between releases.
"""

import importlib

__version__ = '0.1.0'

# name -> module. Loaded on first use (PEP 562), so that a node process, which imports a
# submodule and so runs this file first, does not pay for the whole API at start-up.
_EXPORTS = {
    'Action': 'activeloc_ros.planners.base',
    'Mission': 'activeloc_ros.mission.model',
    'MissionError': 'activeloc_ros.mission.config',
    'MissionResult': 'activeloc_ros.direct_loop',
    'PLANNERS': 'activeloc_ros.planners.registry',
    'Planner': 'activeloc_ros.planners.base',
    'Policy': 'activeloc_ros.solver.policy',
    'PolicyFileError': 'activeloc_ros.solver.policy_file',
    'TargetResult': 'activeloc_ros.direct_loop',
    'cached_policy': 'activeloc_ros.offline',
    'draw_truths': 'activeloc_ros.direct_loop',
    'load_mission': 'activeloc_ros.mission.config',
    'load_policy': 'activeloc_ros.solver.policy_file',
    'make_planner': 'activeloc_ros.planners.registry',
    'precompute': 'activeloc_ros.solver.precompute',
    'run_mission': 'activeloc_ros.direct_loop',
    'save_policy': 'activeloc_ros.solver.policy_file',
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
