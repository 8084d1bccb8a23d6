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

from activeloc_ros.direct_loop import draw_truths, MissionResult, run_mission, TargetResult
from activeloc_ros.mission.config import load_mission, MissionError
from activeloc_ros.mission.model import Mission
from activeloc_ros.offline import cached_policy
from activeloc_ros.planners.base import Action, Planner
from activeloc_ros.planners.registry import make_planner, PLANNERS
from activeloc_ros.solver.policy import Policy
from activeloc_ros.solver.policy_file import load_policy, PolicyFileError, save_policy
from activeloc_ros.solver.precompute import precompute

__version__ = '0.1.0'

__all__ = ['Action', 'Mission', 'MissionError', 'MissionResult', 'PLANNERS', 'Planner',
           'Policy', 'PolicyFileError', 'TargetResult', 'cached_policy', 'draw_truths',
           'load_mission', 'load_policy', 'make_planner', 'precompute', 'run_mission',
           'save_policy']
