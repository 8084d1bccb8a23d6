"""
Mission planner: node ``planner``, a managed (lifecycle) node as Nav2's are.

It executes a precomputed policy (or a baseline planner) against the live estimates: decide
-> ``goal_pose`` -> wait until ``robot_pose`` reaches it -> ``observe_target`` -> wait for
the outcome -> decide again (:mod:`activeloc_ros.nodes.planner_mission`; its inputs:
:mod:`activeloc_ros.nodes.planner_inputs`; arrival: :mod:`activeloc_ros.nodes.arrival`).

Lifecycle (``rclpy.lifecycle``; services ``planner/get_state``, ``planner/change_state``,
so ``ros2 lifecycle get /planner`` and ``ros2 lifecycle set /planner <transition>`` work):

* ``configure`` loads and checks the mission and policy and builds the planner, its
  publishers, subscriptions and timer. A bad mission or policy file fails the transition:
  the reason is logged (error) and published on ``diagnostics`` (status ``planner``, level
  ERROR, key ``lifecycle`` = ``unconfigured``); the node stays up, unconfigured, and keeps
  answering the lifecycle services, so a fixed file can be configured without a restart;
* ``activate`` starts commanding (goals, observe requests);
* ``deactivate`` pauses: no new goal, and a goal being driven to is cancelled by publishing
  the robot's current base pose as the goal; an observation already requested still
  completes. ``activate`` again resumes: it re-sends the goal, or decides;
* ``cleanup`` drops the mission, policy, planner, publishers, subscriptions and timer
  (the ``robot_pose`` subscription, made at construction with its parameters, stays and its
  poses are ignored while unconfigured); ``shutdown`` (from any state) cancels a goal being
  driven to and drops the same; the node then stays, finalized, until the process ends.

Parameter ``autostart`` (default true, read-only) configures and activates the node at
construction, as Nav2's lifecycle manager would, so ``ros2 run activeloc_ros planner_node``
still just works; with a bad file it logs the failure and stays up, unconfigured (exit only
on a signal). A bad start parameter (out of range, not one of the choices) still ends the
process with exit code 2 (:mod:`activeloc_ros.nodes.runner`). ``activeloc sim`` builds the
node with ``autostart`` false and triggers configure and activate itself.

Robot pose: :class:`~activeloc_ros.nodes.pose_input.RobotPoseInput` (``robot_pose_type``
PoseStamped | Odometry | PoseWithCovarianceStamped, ``camera_mount``, ``pose_stddev``); the
policy's views are rig poses, the goals base poses (planner_mission).

Obstacles (:mod:`activeloc_ros.nodes.map_input`; parameters ``occupied_thresh``,
``allow_unknown``, ``robot_radius_m``): ``configure`` reads the mission's map (a bad map file
fails it) and subscribes ``map`` (nav_msgs/OccupancyGrid, reliable, transient local, depth 1);
the World is the planner's and its search planner's (``world``), replaced by each valid map
message (status ``planner/map``); ``cleanup`` drops both. A goal not reached within
``goal_timeout_s`` is unreachable for that target (planner_mission).

Mission state is published on ``diagnostics`` as status ``planner`` with keys ``state``
(waiting | driving | observing | complete), ``target``, ``step``, ``decisions``,
``measurements``, ``misses``, ``failed``, ``lifecycle`` (active | inactive),
``goal_attempts``, ``reason``, ``unreachable`` (views found unreachable so far). When the
policy stops, the node publishes ``state`` = ``complete`` and stops commanding. Rejected
inputs: status ``planner/input``.

Topic names, QoS, status names and the values above are those of
:mod:`activeloc_ros.nodes.interface`, never spelled again here.
"""

from typing import Optional

from activeloc_ros.estimation.detection import MODES as NOISE_MODES
from activeloc_ros.mission.config import load_mission
from activeloc_ros.nodes.diagnostics import StatusPublisher
from activeloc_ros.nodes.interface import NodeName, StatusKey, StatusName
from activeloc_ros.nodes.map_input import MapInput
from activeloc_ros.nodes.params import NodeParameters
from activeloc_ros.nodes.planner_mission import MissionRun
from activeloc_ros.nodes.pose_input import RobotPoseInput
from activeloc_ros.nodes.runner import run_node
from activeloc_ros.planners.arvi import DEFAULT_BUDGET_S
from activeloc_ros.planners.registry import available_planners, make_planner
from activeloc_ros.planners.search import SearchPlanner
from activeloc_ros.solver.policy import Policy
from activeloc_ros.solver.policy_file import load_policy
from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.task import Future

SUCCESS, FAILURE = TransitionCallbackReturn.SUCCESS, TransitionCallbackReturn.FAILURE


class PlannerNode(LifecycleNode):
    """
    The planner as a lifecycle node (module docstring).

    :param policy: an already loaded Policy (in-process simulation); by default
        ``configure`` loads the ``policy_file`` parameter and validates it against
        ``mission``.
    :param kwargs: forwarded to :class:`rclpy.lifecycle.LifecycleNode`.
    :raises ValueError, ParameterException: a bad start parameter, before anything is
        published. File errors fail ``configure`` instead (:attr:`configure_error`).
    """

    def __init__(self, policy: Optional[Policy] = None, **kwargs):
        super().__init__(NodeName.PLANNER.value, **kwargs)
        try:
            p = NodeParameters(self).declare
            p('mission', 'hex10', 'Mission preset name or YAML path; must match the policy '
              'file.', read_only=True)
            p('policy_file', '', 'Policy .npz from `activeloc precompute`; empty: solve at '
              'configure.', read_only=True)
            planners = available_planners()  # the built-in ones and the entry points'
            p('planner', 'dp', f'Planner: one of {", ".join(planners)}.', choices=planners,
              read_only=True)
            p('budget_s', DEFAULT_BUDGET_S, "Wall-clock seconds of one 'arvi' decision "
              '(anytime: the best first action found by then).', bounds=(1e-3, 600.0),
              read_only=True)
            p('seed', 0, 'Seed of randomised planners (the random baseline).',
              bounds=(0, 2 ** 31 - 1), read_only=True)
            p('goal_tolerance_m', 0.25, 'Distance (m) of the base pose to the base goal at '
              'which the robot counts as arrived (Nav2 default 0.25).', bounds=(1e-4, 10.0))
            p('yaw_tolerance_rad', 0.25, 'Heading error (rad) at which the robot counts as '
              'arrived (Nav2 default 0.25).', bounds=(1e-4, 3.2))
            p('goal_stall_s', 2.0, 'Seconds (node clock) standing still outside the '
              'tolerance after which a goal is sent again.', bounds=(0.01, 600.0))
            p('max_goal_attempts', 5, 'Sends of one goal; after the last, the picture is taken '
              'from where the robot stands (with a map: the view is unreachable).',
              bounds=(1, 1000))
            p('goal_timeout_s', 0.0, 'Seconds (node clock) from a decision within which its '
              'goal must be reached, else the view is unreachable for that target; 0: '
              'derived, 10 s + 3 x the travel length (map path, else straight line) / the '
              "mission's max_speed_mps.", bounds=(0.0, 1e6))
            p('observe_timeout_s', 5.0, 'Seconds (node clock) to wait for an observation '
              'outcome before a miss.', bounds=(0.01, 600.0))
            p('stale_timeout_s', 5.0, 'A robot pose older than this (seconds, node clock) '
              'blocks new goals.', bounds=(0.01, 3600.0))
            p('tick_hz', 50.0, 'Rate (steady clock) of the state-machine timer.',
              bounds=(1.0, 1000.0), read_only=True)
            p('noise_mode', 'gaussian', "The sensor's noise mode (its detection model) for "
              'the search views.', choices=NOISE_MODES, read_only=True)
            p('dropout', 0.0, "The sensor's dropout, for the search views.",
              bounds=(0.0, 1.0), read_only=True)
            p('state_file', '', 'State file (JSON) written at every change of phase and '
              'restored at configure; empty: none.', read_only=True)
            autostart = p('autostart', True, 'Configure and activate at start (as a Nav2 '
                          'lifecycle manager would).', read_only=True)
            self.status = StatusPublisher(self)
            try:  # the map parameters' defaults; configure reads the mission (and says why)
                defaults = load_mission(self._param('mission'))
            except Exception:
                defaults = None
            self.map_input = MapInput(self, p, defaults, self.status, StatusName.PLANNER_MAP,
                                      self._on_world, start=False)
            self.pose_input = RobotPoseInput(self, p, self._on_pose,
                                             lambda reason: self._reject('robot_pose', reason))
        except BaseException:
            # Refused at start: leave nothing in the graph (this half-built node's
            # parameter and lifecycle services, /rosout, /parameter_events publishers).
            self.destroy_node()
            raise
        self._policy = policy
        self.run: Optional[MissionRun] = None
        self.done = Future()  # completed by the configured run when its mission completes
        self.configure_error = ''  # why the last configure failed
        self.rejected = 0
        if autostart and self.trigger_configure() == SUCCESS:
            self.trigger_activate()

    # --- lifecycle transitions --------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Load and check the mission and policy, build the planner and its endpoints."""
        param = self._param
        try:
            mission = load_mission(param('mission'))
            kind, policy, policy_file = param('planner'), self._policy, param('policy_file')
            if policy is None and kind == 'dp' or policy_file:
                policy = self._load_policy(policy_file, mission)
            options = {'budget_s': param('budget_s')} if kind == 'arvi' else {}
            planner = make_planner(kind, mission, policy, seed=param('seed'), **options)
            if planner.search is None:
                planner.search = SearchPlanner(mission, param('noise_mode'), param('dropout'))
            self._set_world(planner, self.map_input.reset(mission))
            self.run = MissionRun(self, mission, planner, self.pose_input.mount, self.status,
                                  self._reject, param('state_file'))
            self.run.restore()
            self.map_input.subscribe()
        except Exception as exc:
            self.map_input.destroy()
            self.configure_error = str(exc)
            self.get_logger().error(f'configure failed: {exc}')
            self.status.publish(StatusName.PLANNER, DiagnosticStatus.ERROR, 'configure failed',
                                [('lifecycle', 'unconfigured'), (StatusKey.REASON, str(exc))])
            return FAILURE
        self.configure_error = ''
        self.done = self.run.done
        self.get_logger().info(
            f'planner {planner.name!r} ready for mission {mission.name!r} '
            f'({len(self.run.names)} targets)')
        return SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Enable the publishers and start (or resume) commanding."""
        result = super().on_activate(state)
        if result == SUCCESS:
            self.run.activate()
        return result

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Pause: cancel the goal being driven to (publishers still enabled), then disable."""
        self.run.deactivate()
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Drop the mission, policy, planner, publishers, subscriptions and timer."""
        self._drop_run()
        return super().on_cleanup(state)

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """End from any state: cancel a goal being driven to, drop the mission."""
        if self.run is not None and self.run.active:
            self.run.deactivate()
        self._drop_run()
        return SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Recover from a transition that raised: drop the mission, back to unconfigured."""
        self.get_logger().error(f'lifecycle transition from {state.label!r} raised: '
                                'mission dropped, node unconfigured')
        self._drop_run()
        return SUCCESS

    # --- helpers ----------------------------------------------------------------------
    def _param(self, name: str):
        return self.get_parameter(name).value

    def _load_policy(self, path: str, mission) -> Policy:
        if path:
            return load_policy(path, expected=mission)
        from activeloc_ros.solver.precompute import precompute
        self.get_logger().info('no policy_file given: solving the mission now')
        return precompute(mission)

    def _drop_run(self) -> None:
        self.map_input.destroy()
        if self.run is not None:
            self.run.destroy()
            self.run = None

    @staticmethod
    def _set_world(planner, world) -> None:
        """Give the planner and its search planner the World (None: free space)."""
        planner.world = world
        if planner.search is not None:
            planner.search.world = world

    def _on_world(self, world) -> None:
        if self.run is not None:
            self._set_world(self.run.planner, world)

    def _on_pose(self, pose) -> None:
        if self.run is not None:
            self.run.on_pose(pose)

    def _reject(self, what: str, reason: str) -> None:
        self.rejected += 1
        self.get_logger().warning(f'{what} rejected: {reason}', throttle_duration_sec=5.0)
        self.status.publish(StatusName.PLANNER_INPUT, DiagnosticStatus.WARN, f'{what} rejected',
                            [('input', what), (StatusKey.REASON, reason),
                             ('rejected_total', self.rejected)])

    # --- the configured mission, for callers and tests (None while unconfigured) -------
    @property
    def world(self):
        """Return the World the planner plans in (None: free space or unconfigured)."""
        return self.map_input.world

    @property
    def planner(self):
        """Return the planner deciding the actions."""
        return self.run.planner if self.run else None

    @property
    def mission(self):
        """Return the Mission."""
        return self.run.mission if self.run else None

    @property
    def names(self):
        """Return the target names."""
        return self.run.names if self.run else []

    @property
    def state(self):
        """Return the mission phase (a PlannerState)."""
        return self.run.state.phase if self.run else None

    @property
    def pose(self):
        """Return the latest valid RobotPose (None before the first)."""
        return self.run.inputs.pose if self.run else None

    @property
    def estimates(self):
        """Return the latest valid (x, P) per target."""
        return self.run.inputs.estimates if self.run else []

    @property
    def clouds(self):
        """Return the latest valid belief cloud (or None) per target."""
        return self.run.inputs.clouds if self.run else []

    @property
    def goal(self):
        """Return the current view (rig pose Action)."""
        return self.run.goal if self.run else None

    @property
    def decisions(self) -> int:
        """Return the number of decisions taken."""
        return self.run.state.decisions if self.run else 0

    @property
    def path(self):
        """Return the rig centres reached at each observation."""
        return self.run.state.path if self.run else []

    @property
    def outcomes(self):
        """Return measured? per observation."""
        return self.run.state.outcomes if self.run else []

    @property
    def latencies(self):
        """Return the seconds per decision."""
        return self.run.state.latencies if self.run else []

    @property
    def distance_m(self) -> float:
        """Return the length of the rig's path through every observation position."""
        return self.run.distance_m if self.run else 0.0


def main(args=None):
    """Run the planner node until shutdown (autostart: configured and active at once)."""
    run_node(PlannerNode, NodeName.PLANNER.value, args)


if __name__ == '__main__':
    main()
