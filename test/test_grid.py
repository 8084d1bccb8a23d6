"""Tests of the polar view grid against its definition, with the layout written out in loops."""

import math

from activeloc_ros.mission.model import GridConfig
from activeloc_ros.solver.grid import ViewGrid
import numpy as np
import pytest

CONFIGS = [
    GridConfig(),
    GridConfig(radius_m=20.0, rings=2, bearings=3),
    GridConfig(radius_m=5.0, rings=1, bearings=1),
    GridConfig(radius_m=9.0, rings=3, bearings=8),
]


@pytest.mark.parametrize('cfg', CONFIGS)
def test_view_layout(cfg):
    grid = ViewGrid(cfg)
    assert grid.n_views == cfg.rings * cfg.bearings == cfg.n_views
    for k in range(1, cfg.rings + 1):
        r = k * cfg.radius_m / cfg.rings
        for a in range(cfg.bearings):
            phi = 2.0 * math.pi * a / cfg.bearings
            idx = (k - 1) * cfg.bearings + a
            assert grid.radii[idx] == pytest.approx(r, rel=1e-14)
            assert grid.bearings[idx] == pytest.approx(phi, abs=1e-14)
            np.testing.assert_allclose(grid.offsets[idx], [r * math.cos(phi), r * math.sin(phi)],
                                       rtol=0, atol=1e-12 * cfg.radius_m)
            # the rig faces the centre: heading = direction from the view to the centre
            to_centre = -grid.offsets[idx]
            expected = math.atan2(to_centre[1], to_centre[0])
            diff = (grid.headings[idx] - expected + math.pi) % (2.0 * math.pi) - math.pi
            assert abs(diff) < 1e-12, (idx, grid.headings[idx], expected)
            assert 0.0 <= grid.headings[idx] < 2.0 * math.pi
    # outer ring, bearing order
    outer = [(cfg.rings - 1) * cfg.bearings + a for a in range(cfg.bearings)]
    np.testing.assert_array_equal(grid.entry, outer)
    np.testing.assert_allclose(grid.radii[grid.entry], cfg.radius_m, rtol=1e-14)
    assert np.all(np.diff(grid.bearings[grid.entry]) > 0)


@pytest.mark.parametrize('cfg', CONFIGS)
def test_distances(cfg):
    grid = ViewGrid(cfg)
    n = grid.n_views
    assert grid.dist.shape == (n, n)
    for p in range(n):
        for q in range(n):
            dx = grid.offsets[p][0] - grid.offsets[q][0]
            dy = grid.offsets[p][1] - grid.offsets[q][1]
            assert grid.dist[p, q] == pytest.approx(math.sqrt(dx * dx + dy * dy), abs=1e-12)
        assert grid.dist[p, p] == 0.0
    np.testing.assert_array_equal(grid.dist, grid.dist.T)
    if n > 1:
        # the law of cosines between two views at radii r1, r2 and bearings phi1, phi2
        r1, r2 = grid.radii[0], grid.radii[-1]
        dphi = grid.bearings[-1] - grid.bearings[0]
        expected = math.sqrt(r1 ** 2 + r2 ** 2 - 2.0 * r1 * r2 * math.cos(dphi))
        assert grid.dist[0, n - 1] == pytest.approx(expected, rel=1e-12)


def test_positions_and_nearest_view():
    grid = ViewGrid(GridConfig(radius_m=36.0, rings=10, bearings=10))
    centre = np.array([100.0, -40.0])
    pos = grid.positions(centre)
    np.testing.assert_allclose(pos - centre, grid.offsets, atol=1e-12)
    rng = np.random.default_rng(4)
    for _ in range(300):
        p = centre + rng.uniform(-50.0, 50.0, 2)
        best, best_d = 0, math.inf
        for k in range(grid.n_views):
            d = (pos[k][0] - p[0]) ** 2 + (pos[k][1] - p[1]) ** 2
            if d < best_d:
                best, best_d = k, d
        assert grid.nearest_view(centre, p) == best
    for k in range(grid.n_views):
        assert grid.nearest_view(centre, pos[k]) == k
    # an exact tie: the four views of a ring of radius 2 are all at squared distance 4.0
    # from the centre in floating point (the cos/sin residues ~1e-16 vanish when squared)
    ring = ViewGrid(GridConfig(radius_m=2.0, rings=1, bearings=4))
    d2 = np.sum(ring.offsets ** 2, axis=1)
    assert np.all(d2 == 4.0)
    assert ring.nearest_view([0.0, 0.0], [0.0, 0.0]) == 0


def test_paper_grid_numbers():
    grid = ViewGrid(GridConfig())
    np.testing.assert_allclose(np.unique(np.round(grid.radii, 9)), 3.6 * np.arange(1, 11))
    assert grid.entry.tolist() == list(range(90, 100))
    # adjacent outer-ring views are 2 R sin(pi / N_phi) apart
    assert grid.dist[90, 91] == pytest.approx(72.0 * math.sin(math.pi / 10.0), rel=1e-12)
    # opposite outer-ring views are a diameter apart
    assert grid.dist[90, 95] == pytest.approx(72.0, rel=1e-12)


def test_arrays_read_only():
    grid = ViewGrid(GridConfig())
    for arr in (grid.offsets, grid.headings, grid.radii, grid.entry, grid.dist):
        with pytest.raises(ValueError):
            arr[0] = 0
