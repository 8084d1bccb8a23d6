"""
Typed, immutable mission description, and the mission YAML schema.

Each field's metadata is its entry in the YAML schema (kind, bounds, YAML key, meaning; see
:mod:`activeloc_ros.mission.fields` and :mod:`activeloc_ros.mission.schema`): validation
(:func:`activeloc_ros.mission.config.mission_from_dict`), the canonical YAML
(:func:`~activeloc_ros.mission.config.dump_mission`) and the table in docs/config_schema.md
(:mod:`activeloc_ros.mission.schema_doc`) are all generated from it. The defaults are the
paper's values. Everything downstream (sensor model, solvers, nodes) takes these objects as
its only source of parameters.
"""

from dataclasses import dataclass
import math
import os
import re
from typing import Optional, Tuple

from activeloc_ros.mission import fields, schema
from activeloc_ros.mission.units import fov_rad_to_deg
import numpy as np

#: Most targets a mission may have (beyond ~18 the exact global DP does not fit in memory;
#: the approximate planner serves any number, solver.window_dp).
MAX_TARGETS = 200
#: A target name is used in ROS topic names (``/targets/<name>/estimate``).
TARGET_NAME_RE = re.compile(r'^[A-Za-z][A-Za-z0-9_]*$')

# Shorthands for the bounds of the declarations below.
_POSITIVE = {'low': 0, 'low_open': True}
_COUNT = {'low': 1}
_OPEN_UNIT = {'low': 0, 'high': 1, 'low_open': True, 'high_open': True}


@dataclass(frozen=True)
class SensorConfig:
    """Stereo rig: image width W (px), FOV (rad), baseline b (m), pixel noise sigma (px)."""

    image_width_px: float = fields.number(1024.0, **_POSITIVE, doc='image width W (px)')
    fov_rad: float = fields.number(
        math.radians(70.0), key='fov_deg', low=0, high=180, low_open=True, high_open=True,
        to_yaml=fov_rad_to_deg, from_yaml=math.radians,
        doc='horizontal field of view (deg; stored in radians as SensorConfig.fov_rad)')
    baseline_m: float = fields.number(0.05, **_POSITIVE, doc='stereo baseline b (m)')
    pixel_sigma_px: float = fields.number(1.0, **_POSITIVE, doc='pixel noise sigma (px)')
    min_disparity_px: float = fields.number(1.0, **_POSITIVE,
                                            doc='smallest usable disparity d_min (px)')

    @property
    def focal_px(self) -> float:
        """Focal length f = (W/2) / tan(FOV/2) in pixels."""
        return 0.5 * self.image_width_px / math.tan(0.5 * self.fov_rad)

    # A tiny fov_deg passes '> 0' but underflows to 0 rad (5e-324), or leaves the focal
    # length (W/2) / tan(FOV/2) beyond the largest double (1e-308).
    SCHEMA_RULES = (('fov_rad', lambda v: '' if v['fov_rad'] > 0.0 and math.isfinite(
        0.5 * v['image_width_px'] / math.tan(0.5 * v['fov_rad'])) else
        'too small: the focal length (W/2) / tan(FOV/2) is not finite at W = '
        f"{v['image_width_px']!r} px"),)


@dataclass(frozen=True)
class GridConfig:
    """Polar view grid: N_r rings up to radius R (m), N_phi bearings."""

    radius_m: float = fields.number(36.0, **_POSITIVE, doc='outer ring radius R (m)')
    rings: int = fields.integer(10, **_COUNT, doc='number of rings N_r')
    bearings: int = fields.integer(10, **_COUNT, doc='number of bearings N_phi')

    @property
    def n_views(self) -> int:
        """Return the number of views V = N_r * N_phi."""
        return self.rings * self.bearings


@dataclass(frozen=True)
class CovSpaceConfig:
    """Covariance set C (paper eqs. 6-9): counts N_L, N_A, N_T and gains kappa_L, kappa_A."""

    n_lambda: int = fields.integer(10, **_COUNT, doc='eigenvalue count N_L')
    n_alpha: int = fields.integer(10, **_COUNT, doc='aspect-ratio count N_A')
    n_theta: int = fields.integer(15, **_COUNT, doc='orientation count N_T')
    kappa_lambda: float = fields.number(15.0, **_POSITIVE, doc='eigenvalue gain kappa_L')
    kappa_alpha: float = fields.number(12.0, **_POSITIVE, doc='aspect-ratio gain kappa_A')

    @property
    def size(self) -> int:
        """|C| = 1 + N_L * N_A * N_T (index 0 is the zero matrix)."""
        return 1 + self.n_lambda * self.n_alpha * self.n_theta


@dataclass(frozen=True)
class PlannerConfig:
    """Objective weight rho, discounts, and the online miss rules."""

    rho: float = fields.number(5e-4, low=0, high=1, doc='objective weight rho')
    gamma_local: float = fields.number(0.9, **_OPEN_UNIT, doc='discount of the local DP')
    gamma_global: float = fields.number(0.9999, **_OPEN_UNIT, doc='discount of the global DP')
    rho_sweep: Tuple[float, ...] = fields.number_list(
        (), item=fields.Number(low=0, high=1), doc='rho values the benchmarks sweep (Fig. 1)')
    max_misses: int = fields.integer(
        60, **_COUNT, doc='safety bound: consecutive misses before a target is marked failed '
        '(the search gives a target up earlier, once it is searched out)')


def _start_on_first_ring(mission: dict) -> np.ndarray:
    """Return the default start: the first target's outer ring at bearing 0."""
    first = mission['targets'][0]
    radius = (first.grid or mission['grid']).radius_m
    return fields.frozen_array(first.prior_mean + np.array([radius, 0.0]), (2,))


@dataclass(frozen=True)
class RobotConfig:
    """Robot start pose (x, y, yaw) in `map` and its kinematic speed limit (m/s)."""

    start: np.ndarray = fields.point(
        None, derive=_start_on_first_ring, needs=('targets', 'grid'),
        default_doc="first target's `prior_mean` + [R, 0], R its grid radius",
        doc='start position [x, y] in `map` (m)')
    start_yaw: float = fields.number(0.0, doc='start heading (rad)')
    max_speed_mps: float = fields.number(2.0, **_POSITIVE, doc='speed limit (m/s)')


@dataclass(frozen=True)
class TargetConfig:
    """
    One static point target.

    prior_mean (2,), prior_cov (2, 2) symmetric PD, true_position (2,) or None,
    grid: a per-target view grid, or None to use the mission's.
    """

    name: str = fields.text(pattern=TARGET_NAME_RE, why='it is used in ROS topic names',
                            doc='target name, unique in the mission')
    prior_mean: np.ndarray = fields.point(doc='prior mean [x, y] (m)')
    prior_cov: np.ndarray = fields.covariance(doc='prior covariance (m^2)')
    true_position: Optional[np.ndarray] = fields.point(
        None, optional=True, doc='true position (simulation needs it); null: unknown')
    grid: Optional[GridConfig] = schema.override(
        'grid', ('radius_m',), doc="this target's view grid; null: the mission's")


@dataclass(frozen=True)
class MapConfig:
    """
    The obstacles of the site: a map_server map file (YAML + image), and how to read it.

    `base_dir` is not part of the YAML: the folder `file` is relative to, set when the mission
    is loaded (the mission file's folder). A mission read without one (e.g. embedded in a
    policy file) keeps `sha256` and has no `path`.
    """

    file: str = fields.text(doc='map_server map YAML file (it names the PGM/PNG image), '
                            'relative to the mission file')
    robot_radius_m: float = fields.number(0.3, low=0, doc='obstacles are inflated by this '
                                          'radius (m) for where the robot may stand and drive')
    allow_unknown: bool = fields.flag(False, doc='unknown cells are free (otherwise they are '
                                      'obstacles)')
    sha256: Optional[str] = fields.text(
        None, optional=True, pattern=re.compile(r'^[0-9a-f]{64}$'),
        why='64 lowercase hex digits', default_doc='computed from the files',
        doc='sha256 of the map YAML text and its image; given: the files must match it')
    base_dir: str = ''

    @property
    def path(self) -> Optional[str]:
        """Return where the map YAML is (base_dir joined with file); None without base_dir."""
        return os.path.join(self.base_dir, self.file) if self.base_dir else None


@dataclass(frozen=True)
class Mission:
    """A whole mission; `canonical_yaml` is the exact text its sha256 is taken over."""

    name: str = fields.text(doc='mission name')
    sensor: SensorConfig = schema.section(SensorConfig, doc='stereo rig')
    grid: GridConfig = schema.section(GridConfig, doc='view grid of every target')
    cov_space: CovSpaceConfig = schema.section(CovSpaceConfig, key='covariance_space',
                                               doc='covariance set C')
    planner: PlannerConfig = schema.section(PlannerConfig, doc='planner settings')
    robot: RobotConfig = schema.section(RobotConfig, doc='robot start and speed')
    targets: Tuple[TargetConfig, ...] = schema.sections(
        TargetConfig, noun='target', min_items=1, max_items=MAX_TARGETS, unique='name',
        doc='static point targets')
    map: Optional[MapConfig] = schema.section(  # noqa: A003 (the YAML key and its name)
        MapConfig, default=None, optional=True, default_doc='null',
        doc='obstacles (README, "Obstacles"); null: free space, as in the paper')
    canonical_yaml: str = ''
    sha256: str = ''
    source: str = ''

    @property
    def n_targets(self) -> int:
        """Return the number of targets M."""
        return len(self.targets)

    def target_grid(self, i: int) -> GridConfig:
        """Return the view grid of target i (its own, or the mission's)."""
        return self.targets[i].grid or self.grid

    def target_index(self, name: str) -> int:
        """Return the index of the target called `name`; ValueError if unknown."""
        for i, t in enumerate(self.targets):
            if t.name == name:
                return i
        raise ValueError(f'unknown target name {name!r}')
