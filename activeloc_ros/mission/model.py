"""
Typed, immutable mission description.

The loader in :mod:`activeloc_ros.mission.config` builds these objects from YAML after
validating every field; everything downstream (sensor model, solvers, nodes) takes them
as its only source of parameters.
"""

from dataclasses import dataclass
import math
from typing import Optional, Tuple

import numpy as np


def _frozen_array(values, shape) -> np.ndarray:
    arr = np.array(values, dtype=float).reshape(shape)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class SensorConfig:
    """Stereo rig: image width W (px), FOV (rad), baseline b (m), pixel noise sigma (px)."""

    image_width_px: float = 1024.0
    fov_rad: float = math.radians(70.0)
    baseline_m: float = 0.05
    pixel_sigma_px: float = 1.0
    min_disparity_px: float = 1.0

    @property
    def focal_px(self) -> float:
        """Focal length f = (W/2) / tan(FOV/2) in pixels."""
        return 0.5 * self.image_width_px / math.tan(0.5 * self.fov_rad)


@dataclass(frozen=True)
class GridConfig:
    """Polar view grid: N_r rings up to radius R (m), N_phi bearings."""

    radius_m: float = 36.0
    rings: int = 10
    bearings: int = 10

    @property
    def n_views(self) -> int:
        """Return the number of views V = N_r * N_phi."""
        return self.rings * self.bearings


@dataclass(frozen=True)
class CovSpaceConfig:
    """Covariance set C (paper eqs. 6-9): counts N_L, N_A, N_T and gains kappa_L, kappa_A."""

    n_lambda: int = 10
    n_alpha: int = 10
    n_theta: int = 15
    kappa_lambda: float = 15.0
    kappa_alpha: float = 12.0

    @property
    def size(self) -> int:
        """|C| = 1 + N_L * N_A * N_T (index 0 is the zero matrix)."""
        return 1 + self.n_lambda * self.n_alpha * self.n_theta


@dataclass(frozen=True)
class PlannerConfig:
    """Objective weight rho, discounts, and the online miss rules."""

    rho: float = 5e-4
    gamma_local: float = 0.9
    gamma_global: float = 0.9999
    rho_sweep: Tuple[float, ...] = ()
    max_misses: int = 15


@dataclass(frozen=True)
class RobotConfig:
    """Robot start pose (x, y, yaw) in `map` and its kinematic speed limit (m/s)."""

    start: np.ndarray = None
    start_yaw: float = 0.0
    max_speed_mps: float = 2.0


@dataclass(frozen=True)
class TargetConfig:
    """
    One static point target.

    prior_mean (2,), prior_cov (2, 2) symmetric PD, true_position (2,) or None,
    grid: a per-target view grid, or None to use the mission's.
    """

    name: str
    prior_mean: np.ndarray
    prior_cov: np.ndarray
    true_position: Optional[np.ndarray] = None
    grid: Optional[GridConfig] = None


@dataclass(frozen=True)
class Mission:
    """A whole mission; `canonical_yaml` is the exact text its sha256 is taken over."""

    name: str
    sensor: SensorConfig
    grid: GridConfig
    cov_space: CovSpaceConfig
    planner: PlannerConfig
    robot: RobotConfig
    targets: Tuple[TargetConfig, ...]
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
