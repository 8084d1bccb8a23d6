"""Tiny missions for the global-planner tests: a 2 x 3 grid and a 19-member covariance set."""

from activeloc_ros.mission.config import mission_from_dict

ISO = [[100.0, 0.0], [0.0, 100.0]]


def tiny(means, covs=None, rho=0.01, gamma=0.99, start=(-40.0, 5.0), name='tiny'):
    """Build a mission of targets at `means` (priors `covs`, default ISO each)."""
    covs = covs or [ISO] * len(means)
    return mission_from_dict({
        'name': name,
        'grid': {'radius_m': 20.0, 'rings': 2, 'bearings': 3},
        'covariance_space': {'n_lambda': 3, 'n_alpha': 2, 'n_theta': 3,
                             'kappa_lambda': 6.0, 'kappa_alpha': 3.0},
        'planner': {'rho': rho, 'gamma_local': 0.9, 'gamma_global': gamma},
        'robot': {'start': list(start)},
        'targets': [{'name': f't{i}', 'prior_mean': list(m), 'prior_cov': c}
                    for i, (m, c) in enumerate(zip(means, covs))],
    }, name)
