"""
Shared helpers of the ROS test modules (not a test module).

* a small two-target mission (rings 3, bearings 6, radius 12 m; the default stereo sensor
  sees 36 m, so every view is in range) whose true positions can be drawn per seed from
  the priors, and its policy (the solve takes a few milliseconds);
* in-process runs of the four real nodes on one executor in a fresh Context (or spun in a
  background thread, for clients in another Context);
* a probe node recording what the nodes publish, with ``wait_until`` (a future completed
  by a timer; ``spin_until_future_complete`` with a deadline, no sleeps);
* child processes of the nodes' console scripts (``python -m`` when the scripts are not
  installed), stopped by signalling their group;
* node inputs built field by field (a measurement may hold NaN), stamps of a node's clock,
  and the reason PlannerNode's configure fails with for a bad policy file;
* ROS_DOMAIN_IDs claimed host-wide for the duration of a test
  (:func:`ros_isolation.claimed_domain`).

The session's DDS isolation is set up by ``conftest.py`` (``ros_isolation``).
"""

import contextlib
import copy
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import sysconfig
import time

from activeloc_ros.direct_loop import mission_truths, summarize
from activeloc_ros.mission.config import load_mission
from activeloc_ros.nodes import interface
from activeloc_ros.nodes.conversions import pose_cov_to_numpy, seconds_to_stamp, status_values
from activeloc_ros.solver.policy_file import save_policy
from activeloc_ros.solver.precompute import precompute
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
import numpy as np
from ros_isolation import claimed_domain
import yaml

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
TIMEOUT = 10.0

# Two targets 30 m apart; a 3 x 6 polar grid of radius 12 m; priors sigma = 2 m.
SMALL_MISSION = {
    'name': 'small2',
    'grid': {'radius_m': 12.0, 'rings': 3, 'bearings': 6},
    'covariance_space': {'n_lambda': 6, 'n_alpha': 3, 'n_theta': 4},
    'planner': {'rho': 0.005, 'gamma_local': 0.9, 'gamma_global': 0.999},
    'robot': {'start': [-20.0, 0.0], 'max_speed_mps': 2.0},
    'targets': [
        {'name': 'a', 'prior_mean': [0.0, 0.0], 'prior_cov': [[4.0, 0.0], [0.0, 4.0]],
         'true_position': [1.0, -1.0]},
        {'name': 'b', 'prior_mean': [30.0, 0.0], 'prior_cov': [[4.0, 1.0], [1.0, 3.0]],
         'true_position': [29.0, 1.5]},
    ],
}
NAMES = [t['name'] for t in SMALL_MISSION['targets']]
PRIOR_A = (np.zeros(2), 4.0 * np.eye(2))  # the prior of target 'a'
PLANNER_TOPICS = ('/goal_pose', '/observe_target', '/planner/path', '/planner/markers',
                  '/diagnostics')

NODE_MODULES = {
    'planner_node': 'activeloc_ros.nodes.planner_node',
    'stereo_sensor_node': 'activeloc_ros.nodes.stereo_sensor_node',
    'kf_node': 'activeloc_ros.nodes.kf_node',
    'robot_sim_node': 'activeloc_ros.nodes.robot_sim_node',
    'activeloc': 'activeloc_ros.cli',
}
NODE_NAMES = {'planner_node': 'planner', 'stereo_sensor_node': 'stereo_sensor',
              'kf_node': 'kf', 'robot_sim_node': 'robot_sim'}


# --- missions ---------------------------------------------------------------------------
def mission_dict(seed=None, **changes):
    """
    Return the small mission as a dict; `seed` draws its true positions from the priors.

    :param changes: top-level sections replaced (e.g. planner={...}).
    """
    data = copy.deepcopy(SMALL_MISSION)
    data.update(copy.deepcopy(changes))
    if seed is not None:
        rng = np.random.default_rng([int(seed), 7919])
        for target in data['targets']:
            target['true_position'] = rng.multivariate_normal(
                target['prior_mean'], target['prior_cov']).tolist()
    return data


def write_mission(folder, seed=None, name='mission.yaml', **changes):
    """Write the small mission (see :func:`mission_dict`) to folder/name; return the path."""
    path = pathlib.Path(folder) / name
    path.write_text(yaml.safe_dump(mission_dict(seed, **changes)), encoding='utf-8')
    return str(path)


def mission_and_policy(path):
    """Return (Mission, Policy) of a mission file."""
    mission = load_mission(path)
    return mission, precompute(mission)


def write_policy(mission_path, policy_path=None):
    """Solve the mission at `mission_path` and save its policy beside it; return the path."""
    _, policy = mission_and_policy(mission_path)
    policy_path = policy_path or str(pathlib.Path(mission_path).with_suffix('.npz'))
    save_policy(policy, policy_path)
    return policy_path


def nees(x, P, truth):
    """Return the normalised estimation error squared (x - t)^T P^-1 (x - t)."""
    err = np.asarray(x, dtype=float) - np.asarray(truth, dtype=float)
    return float(err @ np.linalg.solve(np.asarray(P, dtype=float), err))


# --- in-process ROS ---------------------------------------------------------------------
@contextlib.contextmanager
def fresh_context(domain_id=None):
    """
    Yield a new initialised rclpy Context; shut it down afterwards.

    :param domain_id: the ROS domain; by default one claimed for this context alone
        (:func:`claimed_domain`).
    """
    import rclpy
    from rclpy.context import Context
    with contextlib.ExitStack() as stack:
        if domain_id is None:
            domain_id = stack.enter_context(claimed_domain())
        ctx = Context()
        rclpy.init(context=ctx, domain_id=domain_id)
        try:
            yield ctx
        finally:
            rclpy.try_shutdown(context=ctx)


@contextlib.contextmanager
def spinning(ctx, *nodes):
    """Yield a SingleThreadedExecutor holding `nodes`; shut it and destroy them after."""
    from rclpy.executors import SingleThreadedExecutor
    executor = SingleThreadedExecutor(context=ctx)
    try:
        for node in nodes:
            executor.add_node(node)
        yield executor
    finally:
        try:
            executor.shutdown()
        finally:
            for node in nodes:
                node.destroy_node()


@contextlib.contextmanager
def spinning_in_thread(ctx, *nodes):
    """
    Spin `nodes` on an executor of `ctx` in a background thread while the block runs.

    For a client in another Context on the main thread (the nodes' lifecycle services).
    """
    import threading
    with spinning(ctx, *nodes) as executor:
        thread = threading.Thread(target=executor.spin, name='nodes-executor', daemon=True)
        thread.start()
        try:
            yield executor
        finally:
            executor.shutdown()
            thread.join(timeout=10.0)


def wait_until(executor, node, predicate, timeout=TIMEOUT, period=0.01):
    """
    Spin `executor` until predicate() holds or `timeout` passes; return whether it held.

    The predicate is checked by a timer of `node` completing a future, so the wait is
    ``spin_until_future_complete`` with a deadline: no sleeps.
    """
    from rclpy.task import Future
    future = Future()

    def check():
        if not future.done() and predicate():
            future.set_result(True)

    check()
    timer = node.create_timer(period, check)
    try:
        executor.spin_until_future_complete(future, timeout_sec=timeout)
    finally:
        node.destroy_timer(timer)
    return future.done()


def spin_for(executor, node, seconds):
    """Spin for `seconds` (a negative check: nothing must happen meanwhile)."""
    end = time.monotonic() + seconds
    wait_until(executor, node, lambda: time.monotonic() >= end, timeout=seconds + 5.0)


def make_probe(ctx, targets=NAMES, name='probe', latched_goal=True, pose_type='PoseStamped'):
    """
    Return a node that records goal_pose, robot_pose, estimates and diagnostics.

    `pose_type`: the message type of robot_pose (one participant cannot hold two types
    of one topic).

    Attributes: goals, poses, estimates[name], statuses (DiagnosticStatus list); method
    named(status_name) -> [(status, values dict)].
    """
    from rclpy.node import Node

    class Probe(Node):

        def __init__(self):
            super().__init__(name, context=ctx)
            self.goals, self.poses, self.statuses = [], [], []
            self.estimates = {t: [] for t in targets}
            if latched_goal:
                self.create_subscription(PoseStamped, interface.GOAL_POSE_TOPIC, self.goals.append,
                                         interface.GOAL_POSE_QOS)
            self.create_subscription(interface.ROBOT_POSE_TYPES[pose_type],
                                     interface.ROBOT_POSE_TOPIC, self.poses.append,
                                     interface.ROBOT_POSE_QOS)
            self.create_subscription(DiagnosticArray, interface.DIAGNOSTICS_TOPIC,
                                     lambda msg: self.statuses.extend(msg.status),
                                     interface.DIAGNOSTICS_QOS)
            for target in targets:
                self.create_subscription(PoseWithCovarianceStamped,
                                         interface.estimate_topic(target),
                                         self.estimates[target].append, interface.ESTIMATE_QOS)

        def named(self, status_name):
            return [(s, status_values(s)) for s in self.statuses if s.name == status_name]

        def planner_states(self):
            return [v for _, v in self.named('planner')]

        def complete(self):
            return any(v.get('state') == 'complete' for v in self.planner_states())

    return Probe()


def build_nodes(ctx, mission_path, policy, seed=0, dropout=0.0, time_scale=1000.0,
                noise='gaussian', planner_params=(), kf_params=(), robot_params=(),
                sensor_params=()):
    """Return [robot, sensor, kf, planner] built on `ctx` (not yet spinning)."""
    from activeloc_ros.nodes.kf_node import KalmanFilterNode
    from activeloc_ros.nodes.planner_node import PlannerNode
    from activeloc_ros.nodes.robot_sim_node import RobotSimNode
    from activeloc_ros.nodes.stereo_sensor_node import StereoSensorNode
    from rclpy.parameter import Parameter
    mission = Parameter('mission', value=mission_path)
    nodes = []
    try:
        nodes.append(RobotSimNode(context=ctx, parameter_overrides=[
            mission, Parameter('time_scale', value=float(time_scale)),
            Parameter('publish_rate_hz', value=100.0), *robot_params]))
        nodes.append(StereoSensorNode(context=ctx, parameter_overrides=[
            mission, Parameter('seed', value=int(seed)), Parameter('noise_mode', value=noise),
            Parameter('dropout', value=float(dropout)), *sensor_params]))
        # The kf and the planner use the sensor's detection model (noise mode, dropout) and
        # the kf its seed, as `activeloc sim` passes them.
        detection = [Parameter('noise_mode', value=noise),
                     Parameter('dropout', value=float(dropout))]
        nodes.append(KalmanFilterNode(context=ctx, parameter_overrides=[
            mission, *detection, Parameter('seed', value=int(seed)), *kf_params]))
        nodes.append(PlannerNode(policy=policy, context=ctx, parameter_overrides=[
            mission, *detection, *planner_params]))
    except BaseException:
        for node in nodes:
            node.destroy_node()
        raise
    return nodes


def mission_result(mission, nodes, seed=0, noise='gaussian'):
    """Return the MissionResult of finished in-process nodes (as `activeloc sim` does)."""
    _, _, kf, plan = nodes
    filters = [kf.filters[name] for name in plan.names]
    return summarize(mission, plan.planner, filters, mission_truths(mission),
                     [mission.robot.start] + plan.path, plan.distance_m, len(plan.outcomes),
                     noise, seed, 0.0, plan.latencies, plan.done.done())


def run_in_process(mission_path, policy, seed=0, timeout=30.0, **kwargs):
    """
    Run one mission through the four real nodes on one executor in a fresh Context.

    :return: (MissionResult, number of planner decisions, {name: measurements the kf fused}).
    """
    mission = load_mission(mission_path)
    with fresh_context() as ctx:
        nodes = build_nodes(ctx, mission_path, policy, seed=seed, **kwargs)
        with spinning(ctx, *nodes) as executor:
            plan = nodes[3]
            executor.spin_until_future_complete(plan.done, timeout_sec=timeout)
            assert plan.done.done(), f'seed {seed}: mission not complete in {timeout} s'
            kf = nodes[2]
            counters = kf.fused_counts
            return mission_result(mission, nodes, seed), plan.decisions, counters


def estimate_of(msg):
    """Return (x (2,), P (2, 2)) of an estimate message."""
    return pose_cov_to_numpy(msg)


def measurement(x=(0.5, -0.5), cov=(1.0, 0.0, 0.0, 1.0), frame='map', stamp=None):
    """Build a measurement field by field, so non-finite values can be written."""
    msg = PoseWithCovarianceStamped()
    msg.header.frame_id = frame
    if stamp is not None:
        msg.header.stamp = stamp
    msg.pose.pose.position.x, msg.pose.pose.position.y = float(x[0]), float(x[1])
    msg.pose.pose.orientation.w = 1.0
    covariance = [0.0] * 36
    covariance[0], covariance[1], covariance[6], covariance[7] = (float(c) for c in cov)
    msg.pose.covariance = covariance
    return msg


def now_stamp(node, offset=0.0):
    """Return the stamp of `node`'s clock now, plus `offset` seconds."""
    return seconds_to_stamp(node.get_clock().now().nanoseconds * 1e-9 + offset)


def planner_error(mission_path, policy_path):
    """
    Return the reason PlannerNode's configure fails with for this policy file.

    The node (autostart: configure at construction) stays up and unconfigured, with none of
    the mission's publishers in the graph.
    """
    from activeloc_ros.nodes.planner_node import PlannerNode
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    with fresh_context() as ctx:
        probe = Node('graph_probe', context=ctx)
        plan = PlannerNode(context=ctx, parameter_overrides=[
            Parameter('mission', value=mission_path),
            Parameter('policy_file', value=policy_path)])
        try:
            assert plan.run is None and plan.configure_error
            assert lifecycle_label(plan) == 'unconfigured'
            with spinning(ctx, probe) as executor:
                spin_for(executor, probe, 0.2)
                assert 'planner' in probe.get_node_names()
                for topic in PLANNER_TOPICS:
                    if topic != '/diagnostics':
                        assert not probe.get_publishers_info_by_topic(topic), topic
        finally:
            plan.destroy_node()
    return plan.configure_error


def lifecycle_label(node):
    """Return the label of a lifecycle node's current state ('unconfigured', 'active', ...)."""
    return node._state_machine.current_state[1]


def _lifecycle_call(executor, node, service, srv_type, request, timeout, attempts=1):
    """
    Call `service` and return its answer; ask up to `attempts` times (idempotent calls only).

    A client can see the service ready before the server has matched the client's reply
    reader, and the answer is then lost (seen once in CI, with four planners starting at
    once): an idempotent request may simply be sent again.
    """
    client = node.create_client(srv_type, service)
    try:
        assert wait_until(executor, node, client.service_is_ready, timeout=timeout), service
        for _ in range(attempts):
            future = client.call_async(request)
            executor.spin_until_future_complete(future, timeout_sec=timeout)
            if future.done():
                return future.result()
            client.remove_pending_request(future)
        raise AssertionError(f'{service}: no answer within {timeout} s, {attempts} times')
    finally:
        node.destroy_client(client)


def lifecycle_get(executor, node, target, timeout=TIMEOUT):
    """Return the state label of lifecycle node `target` (e.g. '/planner') from get_state."""
    from lifecycle_msgs.srv import GetState
    return _lifecycle_call(executor, node, f'{target}/get_state', GetState,
                           GetState.Request(), timeout, attempts=3).current_state.label


def lifecycle_change(executor, node, target, transition, timeout=TIMEOUT):
    """Request `transition` ('configure', 'activate', ...) of `target`; return its success."""
    from lifecycle_msgs.srv import ChangeState
    request = ChangeState.Request()
    request.transition.label = transition
    return _lifecycle_call(executor, node, f'{target}/change_state', ChangeState, request,
                           timeout).success


# --- child processes --------------------------------------------------------------------
def command(script):
    """
    Return the argv prefix that starts a console script.

    The console script installed beside this interpreter (a venv's bin/, whether or not it
    is on PATH), else the one ``shutil.which`` finds, else ``python -m <module>`` from this
    source tree.
    """
    exe = shutil.which(script, path=sysconfig.get_path('scripts')) or shutil.which(script)
    if exe:
        return [exe]
    return [sys.executable, '-m', NODE_MODULES[script]]


def _restore_sigint():
    # A shell that starts a job in the background sets SIGINT to SIG_IGN, and children
    # inherit it; reset it so a child sees SIGINT as it would from a terminal.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


class Child:
    """A child process in its own session, its output in files under `folder`."""

    def __init__(self, script, args, domain, folder, tag=None):
        self.tag = tag or script
        folder = pathlib.Path(folder)
        self.stdout_path = folder / f'{self.tag}.stdout'
        self.stderr_path = folder / f'{self.tag}.stderr'
        env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_LOG_DIR=str(folder / 'ros_log'),
                   PYTHONUNBUFFERED='1', RCUTILS_COLORIZED_OUTPUT='0')
        argv = command(script) + list(args)
        if argv[0] == sys.executable:
            env['PYTHONPATH'] = os.pathsep.join(
                p for p in (str(REPO_ROOT), env.get('PYTHONPATH')) if p)
        self.argv = argv
        with open(self.stdout_path, 'wb') as out, open(self.stderr_path, 'wb') as err:
            self.process = subprocess.Popen(
                argv, stdin=subprocess.DEVNULL, stdout=out, stderr=err, env=env,
                cwd=str(folder), start_new_session=True, preexec_fn=_restore_sigint)

    @property
    def pid(self):
        """Return the process id (also its process group id)."""
        return self.process.pid

    def send(self, signum):
        """Send `signum` to the child's process group (if it still runs)."""
        if self.process.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.process.pid, signum)

    def stop(self, signum=signal.SIGINT, timeout=15.0):
        """Signal the group, wait up to `timeout` s (then SIGKILL); return the exit code."""
        self.send(signum)
        try:
            return self.process.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.send(signal.SIGKILL)
            self.process.wait(timeout=5.0)
            raise AssertionError(f'{self.tag} did not exit within {timeout} s of '
                                 f'{signal.Signals(signum).name}') from None

    def kill(self):
        """SIGKILL the group and reap the process (cleanup; never raises)."""
        self.send(signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.process.wait(timeout=5.0)

    def stderr(self):
        """Return what the child wrote on stderr so far."""
        return self.stderr_path.read_text(encoding='utf-8', errors='replace')

    def stdout(self):
        """Return what the child wrote on stdout so far."""
        return self.stdout_path.read_text(encoding='utf-8', errors='replace')


@contextlib.contextmanager
def children():
    """Yield a list to append Child objects to; SIGKILL every one still running after."""
    started = []
    try:
        yield started
    finally:
        for child in started:
            child.kill()


def ros_args(**params):
    """Return ``--ros-args -p name:=value ...`` for `params` (floats written with repr)."""
    args = ['--ros-args']
    for name, value in params.items():
        text = repr(value) if isinstance(value, float) else str(value)
        if isinstance(value, bool):
            text = 'true' if value else 'false'
        args += ['-p', f'{name}:={text}']
    return args


def chi2_band(n_values, dof=2, level=0.95):
    """Return the band of the mean of `n_values` chi2(dof) variables at `level`."""
    from scipy import stats
    total = n_values * dof
    low, high = stats.chi2.ppf([(1 - level) / 2, (1 + level) / 2], total)
    return low / n_values, high / n_values


__all__ = ['Child', 'NAMES', 'NODE_NAMES', 'PLANNER_TOPICS', 'PRIOR_A', 'REPO_ROOT',
           'SMALL_MISSION', 'TIMEOUT', 'build_nodes', 'chi2_band', 'children', 'claimed_domain',
           'command', 'estimate_of', 'fresh_context', 'lifecycle_change', 'lifecycle_get',
           'lifecycle_label', 'make_probe', 'measurement', 'mission_and_policy', 'mission_dict',
           'mission_result', 'nees', 'now_stamp', 'planner_error', 'ros_args', 'run_in_process',
           'spin_for', 'spinning', 'spinning_in_thread', 'wait_until', 'write_mission',
           'write_policy']
