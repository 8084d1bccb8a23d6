"""
Session set-up shared by every test module.

Before any test module imports rclpy, the session isolates DDS (``ros_isolation``): shared
memory only, localhost discovery, a domain id of its own and the venv's ament prefix, unless
the environment already chose them. So the suite is safe to run on any machine, with or
without a network namespace around it.
"""

import pathlib

import pytest
import ros_isolation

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


@pytest.fixture(scope='session')
def policy_families(tmp_path_factory):
    """
    Return {name: (mission, policy, saved policy path)} of four mission families.

    One target (paper_single), a 4-target lattice (hex4), hex10, and two targets with
    different priors; each solved once per session and saved to a file.
    """
    from activeloc_ros.core.config import load_mission, mission_from_dict
    from activeloc_ros.core.policy_file import save_policy
    from activeloc_ros.core.precompute import precompute
    from activeloc_ros.core.scenarios import make_hex_mission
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
