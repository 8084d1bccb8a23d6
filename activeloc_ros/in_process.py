"""
`activeloc sim`: the four nodes in one process on one executor, one mission to the end.

Unless the environment already chooses a Fast DDS transport (FASTDDS_BUILTIN_TRANSPORTS,
a Fast DDS XML profile, ROS_AUTOMATIC_DISCOVERY_RANGE), the process runs Fast DDS with
shared memory only: a one-process simulation needs no network and sends nothing onto it,
while RViz or other processes on the same host still see its topics.

Writes OUT/summary.json (see :class:`activeloc_ros.direct_loop.MissionResult`) and
OUT/mission.png.

A mission with a map (README, "Obstacles"): the process also publishes the mission's map on
``map`` (nav_msgs/OccupancyGrid, reliable, transient local, depth 1, once, as map_server
does: RViz's Map display and any late node get it), and the summary's ``path`` is the
robot's driven path (robot_sim's start, every waypoint around the obstacles, every drive's
end) with ``distance_m`` its length, instead of the straight lines between observations.

SIGINT / SIGTERM end the mission early: the summary is still written, with
``completed: false``. Every node keeps its state file in OUT/state/ (README,
"Crash-safe state"): a new run removes them first, a run with ``resume`` goes on from them
(an interrupted mission continues where it stopped).
"""

import dataclasses
import json
import os
from pathlib import Path
import signal
import sys
import time
from typing import Optional

TRANSPORT_VARIABLES = ('FASTDDS_BUILTIN_TRANSPORTS', 'FASTRTPS_DEFAULT_PROFILES_FILE',
                       'FASTDDS_DEFAULT_PROFILES_FILE', 'ROS_AUTOMATIC_DISCOVERY_RANGE',
                       'RMW_FASTRTPS_USE_QOS_FROM_XML')


def choose_transport(environ=os.environ) -> str:
    """Select shared-memory-only Fast DDS unless the environment chose a transport."""
    chosen = [v for v in TRANSPORT_VARIABLES if environ.get(v)]
    if chosen:
        return f'transport chosen by the environment ({", ".join(chosen)})'
    environ['FASTDDS_BUILTIN_TRANSPORTS'] = 'SHM'
    return 'Fast DDS shared memory only (FASTDDS_BUILTIN_TRANSPORTS=SHM)'


class _Stop(Exception):
    """Raised from a signal handler to end the mission early."""


def run_sim(mission_arg: Optional[str], policy_path: Optional[str], out_dir: str,
            seed: int = 0, noise: str = 'pixel', planner: str = 'dp',
            time_scale: float = 200.0, timeout_s: float = 600.0, progress: bool = True,
            dropout: float = 0.0, estimator: Optional[str] = None, stop_short: float = 0.0,
            abort: float = 0.0, resume: bool = False, detections: str = 'requested',
            clutter_rate: float = 0.0, association: str = 'jpda',
            rate_hz: float = 0.0) -> dict:
    """
    Run one mission through the real nodes in this process and write its outputs.

    The planner is built unconfigured (``autostart`` false) and driven through its
    lifecycle here: configure (with the policy loaded above), then activate.

    :param estimator: the kf node's measurement_model, 'world' or 'pixel'; default: the
        one made for the noise mode ('pixel' for pixel noise, 'world' for gaussian).
    :param resume: go on from the nodes' state files in out_dir/state (else they are
        removed first).
    :param stop_short: robot_sim's ``stop_short_m`` (an imperfect robot stops up to this
        far short of each goal).
    :param abort: robot_sim's ``abort_probability`` (of giving a goal up mid-way).
    :param detections: 'requested' (the sensor measures the target it is told to) or 'all'
        (the sensor is a camera: ``report_all``, every target in view and ``clutter_rate``
        false detections per picture; the kf's front end associates them with
        ``association``, assuming that clutter rate).
    :param rate_hz: 'all': the sensor also takes pictures at this rate (per wall second:
        the robot runs time_scale times faster), 0: on request only.

    :return: the summary dictionary (also written to out_dir/summary.json).
    """
    transport = choose_transport()
    # Heavy and ROS imports only now, after the transport choice is in os.environ.
    from activeloc_ros.mission.config import load_mission
    from activeloc_ros.direct_loop import mission_truths, summarize
    from activeloc_ros.solver.policy_file import load_policy
    from activeloc_ros.offline import cached_policy
    from activeloc_ros.nodes.kf_node import KalmanFilterNode
    from activeloc_ros.nodes.planner_node import PlannerNode
    from activeloc_ros.nodes.robot_sim_node import RobotSimNode
    from activeloc_ros.nodes.stereo_sensor_node import StereoSensorNode
    from activeloc_ros.world.world import World
    import numpy as np
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.lifecycle import TransitionCallbackReturn
    from rclpy.parameter import Parameter

    t0 = time.perf_counter()
    estimator = estimator or ('pixel' if noise == 'pixel' else 'world')
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    state_dir = out / 'state'
    state_dir.mkdir(exist_ok=True)
    if not resume:
        for old in list(state_dir.glob('*.json')) + list(state_dir.glob('.*.tmp')):
            old.unlink()
    log = (lambda msg: print(msg, file=sys.stderr)) if progress else (lambda msg: None)
    interrupted = []
    # While the policy is loaded or solved (plain Python) a signal stops at once. Once
    # rclpy is running it is only noted: an exception raised inside an executor call can
    # leave a half-built rclpy Task behind (its __del__ then prints a traceback); the spin
    # loop checks the note every 50 ms instead.
    phase = ['prepare']

    def on_signal(signum, frame):
        interrupted.append(signal.Signals(signum).name)
        if phase[0] == 'prepare':
            raise _Stop()

    mission = load_mission(mission_arg)
    World.from_mission(mission)  # a missing or changed map file: stop before any node
    signals = (signal.SIGINT, signal.SIGTERM)
    old_handlers = {s: signal.signal(s, on_signal) for s in signals}

    def restore_handlers():
        for s, h in old_handlers.items():
            signal.signal(s, h)

    try:
        log(f'mission {mission.name}: {mission.n_targets} targets; {transport}')
        policy = None
        if planner == 'dp':
            policy = load_policy(policy_path, expected=mission) if policy_path else \
                cached_policy(mission, log=log)
    except _Stop:
        restore_handlers()
        # Stopped before any node existed: the priors are the final state.
        from activeloc_ros.estimation.kalman import StaticTargetKF
        from activeloc_ros.planners.base import Planner
        idle = Planner(mission.n_targets)
        idle.name = planner
        filters = [StaticTargetKF(t.prior_mean, t.prior_cov) for t in mission.targets]
        result = summarize(mission, idle, filters, mission_truths(mission),
                           [mission.robot.start], 0.0, 0, noise, seed,
                           time.perf_counter() - t0, [], False)
        return _write_outputs(out, mission, result, estimator, interrupted, timeout_s, log)
    except BaseException:
        restore_handlers()
        raise
    phase[0] = 'ros'
    mission_param = Parameter('mission', value=mission_arg or 'hex10')

    def state(node: str) -> Parameter:
        return Parameter('state_file', value=str(state_dir / f'{node}.json'))
    ctx = Context()
    rclpy.init(context=ctx, args=[])
    for s in signals:  # rclpy.init installed its own handlers
        signal.signal(s, on_signal)
    nodes, executor = [], None
    bar = None
    try:
        robot = RobotSimNode(context=ctx, parameter_overrides=[
            mission_param, Parameter('time_scale', value=float(time_scale)),
            Parameter('publish_rate_hz', value=100.0), Parameter('seed', value=int(seed)),
            Parameter('stop_short_m', value=float(stop_short)),
            Parameter('abort_probability', value=float(abort)), state('robot_sim')])
        sensor = StereoSensorNode(context=ctx, parameter_overrides=[
            mission_param, Parameter('noise_mode', value=noise),
            Parameter('seed', value=int(seed)), Parameter('dropout', value=float(dropout)),
            Parameter('report_all', value=detections == 'all'),
            Parameter('clutter_rate', value=float(clutter_rate)),
            Parameter('rate_hz', value=float(rate_hz) if detections == 'all' else 0.0),
            state('stereo_sensor')])
        # The kf's sample beliefs and the planner's search views use the sensor's detection
        # model: the same noise mode and dropout (and the seed) as the sensor.
        kf = KalmanFilterNode(context=ctx, parameter_overrides=[
            mission_param, Parameter('measurement_model', value=estimator),
            Parameter('noise_mode', value=noise), Parameter('dropout', value=float(dropout)),
            Parameter('seed', value=int(seed)),
            Parameter('clutter_rate', value=float(clutter_rate)),
            Parameter('association', value=association), state('kf')])
        plan = PlannerNode(policy=policy, context=ctx, parameter_overrides=[
            mission_param, Parameter('planner', value=planner),
            Parameter('seed', value=int(seed)), Parameter('noise_mode', value=noise),
            Parameter('dropout', value=float(dropout)), Parameter('autostart', value=False),
            state('planner')])
        nodes = [robot, sensor, kf, plan]
        if mission.map is not None:
            nodes.append(_map_publisher(ctx, mission))
        if plan.trigger_configure() != TransitionCallbackReturn.SUCCESS:
            raise ValueError(plan.configure_error)
        plan.trigger_activate()
        executor = SingleThreadedExecutor(context=ctx)
        for node in nodes:
            executor.add_node(node)
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=mission.n_targets, desc='targets done', unit='target',
                       file=sys.stderr, leave=False)
        deadline = time.monotonic() + timeout_s
        try:
            while not interrupted and not plan.done.done() and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.05)
                if bar is not None:
                    finished = sum(t.status != 'open' for t in plan.planner.targets)
                    bar.set_postfix(steps=len(plan.outcomes), refresh=False)
                    bar.update(finished - bar.n)
        except ExternalShutdownException:
            pass
        if bar is not None:
            bar.close()
        completed = plan.done.done()
        filters = [kf.filters[name] for name in plan.names]
        path, distance = [mission.robot.start] + plan.path, plan.distance_m
        if mission.map is not None:  # around the obstacles: the path the robot drove
            path = list(robot.driven_path)
            distance = float(sum(np.linalg.norm(b - a) for a, b in zip(path[:-1], path[1:])))
        result = summarize(mission, plan.planner, filters, mission_truths(mission),
                           path, distance,
                           len(plan.outcomes), noise, seed, time.perf_counter() - t0,
                           plan.latencies, completed,
                           None if detections == 'requested' else
                           [kf.fused_counts[name] for name in plan.names])
    finally:
        restore_handlers()
        if executor is not None:
            executor.shutdown()
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    return _write_outputs(out, mission, result, estimator, interrupted, timeout_s, log)


def _map_publisher(ctx, mission):
    """Return a node that has published the mission's map on ``map``, as map_server does."""
    from activeloc_ros.nodes.conversions import occupancy_grid_message
    from activeloc_ros.nodes.interface import FRAME_ID, MAP_QOS, MAP_TOPIC
    from activeloc_ros.world.occupancy import read_map_file
    from nav_msgs.msg import OccupancyGrid
    from rclpy.node import Node
    node = Node('map_server', context=ctx)
    map_file = read_map_file(mission.map.path)
    publisher = node.create_publisher(OccupancyGrid, MAP_TOPIC, MAP_QOS)
    publisher.publish(occupancy_grid_message(
        map_file.values, map_file.resolution, map_file.origin,
        node.get_clock().now().to_msg(), FRAME_ID))
    return node


def _write_outputs(out: Path, mission, result, estimator, interrupted, timeout_s, log) -> dict:
    """Write summary.json (always) and mission.png (when it can be drawn)."""
    from activeloc_ros.plotting import plot_mission
    summary = dataclasses.asdict(result)
    summary['estimator'] = estimator
    summary['mission'] = mission.name
    summary['mission_sha256'] = mission.sha256
    summary['interrupted_by'] = interrupted[0] if interrupted else None
    if interrupted:
        summary['done_reason'] = f'interrupted by {interrupted[0]}'
    elif not result.completed:
        summary['done_reason'] = f'timed out after {timeout_s:g} s'
    (out / 'summary.json').write_text(json.dumps(summary, indent=2) + '\n')
    try:
        plot_mission(mission, result, out / 'mission.png')
    except Exception as exc:  # a figure must never lose the summary
        log(f'could not draw mission.png: {exc}')
    return summary
