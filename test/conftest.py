"""
Session set-up and the fixtures shared by more than one test module.

Before any test module imports rclpy, the session isolates DDS (``ros_isolation``): shared
memory only, localhost discovery, a domain id of its own and the venv's ament prefix, unless
the environment already chose them. So the suite is safe to run on any machine, with or
without a network namespace around it. The fixtures below import rclpy (and the mission
harness) only when a test asks for them.
"""

import copy
import functools
import math
import pathlib

import numpy as np
import pytest
import ros_isolation
import yaml

ISOLATION = ros_isolation.isolate_environment()

# Two targets with different priors and a small grid, for the policy tests' families.
TWO_PRIORS = {
    'name': 'two_priors',
    'grid': {'radius_m': 20.0, 'rings': 4, 'bearings': 8},
    'covariance_space': {'n_lambda': 8, 'n_alpha': 4, 'n_theta': 6},
    'planner': {'rho': 0.01, 'gamma_local': 0.9, 'gamma_global': 0.999},
    'robot': {'start': [-30.0, 5.0]},
    'targets': [
        {'name': 'a', 'prior_mean': [0.0, 0.0], 'prior_cov': [[16.0, 0.0], [0.0, 16.0]]},
        {'name': 'b', 'prior_mean': [50.0, 10.0], 'prior_cov': [[30.0, 12.0], [12.0, 9.0]]},
    ],
}


def pytest_report_header(config):
    """Say which isolation the session chose (or that the environment chose it)."""
    if not ISOLATION:
        return 'ROS isolation: chosen by the environment'
    return 'ROS isolation: ' + ', '.join(f'{k}={v}' for k, v in sorted(ISOLATION.items()))


# --- rclpy -----------------------------------------------------------------------------------
@pytest.fixture
def context():
    """Yield a fresh rclpy Context in a ROS domain claimed for this test; shut it down after."""
    import mission_harness
    with mission_harness.fresh_context() as ctx:
        yield ctx


@pytest.fixture
def refused():
    """Return check(node, name, value): setting the parameter is refused, its value kept."""
    def check(node, name, value):
        from rclpy.parameter import Parameter
        before = node.get_parameter(name).value
        [result] = node.set_parameters([Parameter(name, value=value)])
        assert not result.successful, f'{name} = {value!r} was accepted'
        assert result.reason
        after = node.get_parameter(name).value
        assert after == before or (isinstance(before, float) and math.isnan(before)
                                   and math.isnan(after))
        return result

    return check


# --- the small mission of mission_harness ----------------------------------------------------
@pytest.fixture
def small_mission(tmp_path):
    """Return the path of the small two-target mission (``mission_harness``) in tmp_path."""
    import mission_harness
    return mission_harness.write_mission(tmp_path)


@pytest.fixture
def small(small_mission):
    """Return (path, Policy) of the small mission, solved."""
    import mission_harness
    return small_mission, mission_harness.mission_and_policy(small_mission)[1]


# --- the mission and probe of the node basics ------------------------------------------------
# t0 is 7.2 m from the view the round trip drives to; t1 has no true position.
BASIC_MISSION = {
    'name': 'nodes_basic',
    'robot': {'start': [10.0, 0.0], 'start_yaw': 0.0, 'max_speed_mps': 2.0},
    'targets': [
        {'name': 't0', 'prior_mean': [0.0, 0.0], 'prior_cov': [[100.0, 0.0], [0.0, 100.0]],
         'true_position': [1.0, 2.0]},
        {'name': 't1', 'prior_mean': [60.0, 0.0], 'prior_cov': [[50.0, 5.0], [5.0, 40.0]]},
    ],
}


@pytest.fixture
def basic_mission(tmp_path):
    """Return the path of BASIC_MISSION in tmp_path (checked to be a valid mission)."""
    from activeloc_ros.mission.config import load_mission
    path = tmp_path / 'nodes_basic.yaml'
    path.write_text(yaml.safe_dump(BASIC_MISSION), encoding='utf-8')
    load_mission(str(path))  # the file must be a valid mission
    return str(path)


@pytest.fixture
def basic_probe():
    """Return the class Probe(ctx, targets=('t0',), namespace=None) of the node basics."""
    return _basic_probe_class()


@functools.lru_cache(maxsize=None)
def _basic_probe_class():
    from activeloc_ros.nodes import interface
    from activeloc_ros.nodes.conversions import status_values
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
    import mission_harness
    from rclpy.node import Node
    from std_msgs.msg import String

    class Probe(Node):
        """Test node: records what the nodes under test publish and publishes their inputs."""

        TIMEOUT = 5.0

        def __init__(self, ctx, targets=('t0',), namespace=None):
            super().__init__('probe', context=ctx, namespace=namespace)
            self.poses = []
            self.estimates = {name: [] for name in targets}
            self.measurements = {name: [] for name in targets}
            self.statuses = []
            self.create_subscription(PoseStamped, interface.ROBOT_POSE_TOPIC, self.poses.append,
                                     interface.ROBOT_POSE_QOS)
            self.create_subscription(DiagnosticArray, interface.DIAGNOSTICS_TOPIC,
                                     lambda msg: self.statuses.extend(msg.status),
                                     interface.DIAGNOSTICS_QOS)
            for name in targets:
                self.create_subscription(
                    PoseWithCovarianceStamped, interface.estimate_topic(name),
                    self.estimates[name].append, interface.ESTIMATE_QOS)
                self.create_subscription(
                    PoseWithCovarianceStamped, interface.measurement_topic(name),
                    self.measurements[name].append, interface.MEASUREMENT_QOS)
            self.goal_pub = self.create_publisher(PoseStamped, interface.GOAL_POSE_TOPIC,
                                                  interface.GOAL_POSE_QOS)
            self.observe_pub = self.create_publisher(String, interface.OBSERVE_TARGET_TOPIC,
                                                     interface.OBSERVE_TARGET_QOS)
            self.measurement_pubs = {
                name: self.create_publisher(PoseWithCovarianceStamped,
                                            interface.measurement_topic(name),
                                            interface.MEASUREMENT_QOS)
                for name in targets}

        def named(self, name):
            """Return the recorded statuses called `name`, as (status, values dict) pairs."""
            return [(s, status_values(s)) for s in self.statuses if s.name == name]

        def wait_until(self, executor, predicate, timeout=TIMEOUT):
            """Spin until predicate() holds (checked by a 100 Hz timer); return whether it did."""
            return mission_harness.wait_until(executor, self, predicate, timeout)

    return Probe


# --- bad policy files of the small mission ---------------------------------------------------
def _npz(path):
    with np.load(path, allow_pickle=False) as npz:
        return {k: npz[k] for k in npz.files}


def _save_npz(path, arrays):
    with open(path, 'wb') as fh:
        np.savez(fh, **arrays)
    return path


def _bad_missing(tmp, good, arrays):
    return tmp / 'does_not_exist.npz'


def _bad_empty(tmp, good, arrays):
    path = tmp / 'empty.npz'
    path.write_bytes(b'')
    return path


def _bad_truncated(tmp, good, arrays):
    data = pathlib.Path(good).read_bytes()
    path = tmp / 'truncated.npz'
    path.write_bytes(data[:len(data) // 2])
    return path


def _bad_random(tmp, good, arrays):
    path = tmp / 'random.npz'
    path.write_bytes(np.random.default_rng(6).bytes(4096))
    return path


def _bad_pickle(tmp, good, arrays):
    arrays = dict(arrays, views=np.array([{'evil': 'pickle'}], dtype=object))
    return _save_npz(tmp / 'pickle.npz', arrays)


def _bad_version(tmp, good, arrays):
    return _save_npz(tmp / 'version.npz', dict(arrays, format_version=np.array(99)))


def _bad_hash(tmp, good, arrays):
    import mission_harness as h
    other = h.write_mission(tmp, name='other.yaml',
                            planner=dict(h.SMALL_MISSION['planner'], rho=0.05))
    return pathlib.Path(h.write_policy(other, str(tmp / 'other_mission.npz')))


def _bad_shape(tmp, good, arrays):
    views = arrays['views']
    return _save_npz(tmp / 'shape.npz', dict(arrays, views=np.concatenate(
        [views, views[:, :1]], axis=1)))


def _bad_nan(tmp, good, arrays):
    value = arrays['local_value'].copy()
    value[0, 3, 2] = np.nan
    return _save_npz(tmp / 'nan.npz', dict(arrays, local_value=value))


def _bad_index(tmp, good, arrays):
    policy = arrays['local_policy'].copy()
    policy[0, 0, 0] = policy.shape[1]  # one past the last view
    return _save_npz(tmp / 'index.npz', dict(arrays, local_policy=policy))


BAD_POLICIES = {
    'missing': (_bad_missing, 'policy file not found'),
    'empty': (_bad_empty, 'policy file is empty'),
    'truncated': (_bad_truncated, 'not an .npz policy file'),
    'random_bytes': (_bad_random, 'not an .npz policy file'),
    'object_array_pickle': (_bad_pickle, 'object (pickled) arrays'),
    'wrong_format_version': (_bad_version, 'format_version is 99'),
    'wrong_mission_hash': (_bad_hash, 'policy was computed for mission sha256'),
    'wrong_shape': (_bad_shape, 'views has shape'),
    'nan_valued': (_bad_nan, 'local_value contains non-finite values'),
    'out_of_range_index': (_bad_index, 'local_policy has values in'),
}


def _make_bad_policy(tmp_path, case):
    import mission_harness as h
    mission_path = h.write_mission(tmp_path)
    good = h.write_policy(mission_path)
    build, words = BAD_POLICIES[case]
    return mission_path, str(build(tmp_path, good, _npz(good))), words


@pytest.fixture(params=sorted(BAD_POLICIES))
def bad_policy(request, tmp_path):
    """Return (mission path, bad policy path, words of its error), once per kind of file."""
    return _make_bad_policy(tmp_path, request.param)


@pytest.fixture
def every_bad_policy(tmp_path):
    """Return {kind: (mission path, bad policy path, words)}, each in a folder of its own."""
    cases = {}
    for case in sorted(BAD_POLICIES):
        folder = tmp_path / case
        folder.mkdir()
        cases[case] = _make_bad_policy(folder, case)
    return cases


# --- the minimal mission of the config tests -------------------------------------------------
MINIMAL = {
    'name': 'mini',
    'targets': [
        {'name': 'a', 'prior_mean': [0.0, 0.0], 'prior_cov': [[100.0, 0.0], [0.0, 100.0]]},
        {'name': 'b', 'prior_mean': [100.0, 0.0], 'prior_cov': [[4.0, 1.0], [1.0, 9.0]],
         'true_position': [101.0, -2.0]},
    ],
}


@pytest.fixture
def minimal_mission():
    """Return a fresh copy of the minimal mission: two targets, every section defaulted."""
    return copy.deepcopy(MINIMAL)


@pytest.fixture
def mission_with():
    """Return changed(pairs): a copy of the minimal mission with each (key path, value) set."""
    def changed(path_and_value):
        data = copy.deepcopy(MINIMAL)
        for keys, value in path_and_value:
            node = data
            for key in keys[:-1]:
                node = node.setdefault(key, {})
            node[keys[-1]] = value
        return data

    return changed


@pytest.fixture
def write_yaml(tmp_path):
    """Return write(data, name='mission.yaml'): YAML text, or a dict dumped, to tmp_path/name."""
    def write(data, name='mission.yaml'):
        path = tmp_path / name
        path.write_text(data if isinstance(data, str) else yaml.safe_dump(data),
                        encoding='utf-8')
        return path

    return write


# --- policies ----------------------------------------------------------------------------
@pytest.fixture(scope='session')
def policy_families(tmp_path_factory):
    """
    Return {name: (mission, policy, saved policy path)} of four mission families.

    One target (paper_single), a 4-target lattice (hex4), hex10, and two targets with
    different priors; each solved once per session and saved to a file.
    """
    from activeloc_ros.mission.config import load_mission, mission_from_dict
    from activeloc_ros.solver.policy_file import save_policy
    from activeloc_ros.solver.precompute import precompute
    from activeloc_ros.mission.scenarios import make_hex_mission
    missions = {
        'paper_single': load_mission('paper_single'),
        'hex4': make_hex_mission(4),
        'hex10': load_mission('hex10'),
        'two_priors': mission_from_dict(TWO_PRIORS, 'two_priors'),
    }
    folder = pathlib.Path(tmp_path_factory.mktemp('policy_families'))
    out = {}
    for name, mission in missions.items():
        policy = precompute(mission)
        path = folder / f'{name}.npz'
        save_policy(policy, path)
        out[name] = (mission, policy, path)
    return out
