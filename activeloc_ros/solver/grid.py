"""
Polar view grid W_i around a target estimate (README, 'How it works').

Rings r_k = k R / N_r (k = 1..N_r), bearings phi_a = 2 pi a / N_phi (a = 0..N_phi-1),
view index (k-1) N_phi + a; at every view the rig faces the grid centre. The boundary
(entry views) is the outer ring in bearing order.
"""

from activeloc_ros.mission.model import GridConfig
import numpy as np


class ViewGrid:
    """
    View offsets relative to the grid centre.

    Attributes: offsets (V, 2) in metres, headings (V,) in rad (towards the centre),
    radii (V,), entry (E,) view indices of the outer ring, dist (V, V) pairwise distances.
    """

    def __init__(self, grid: GridConfig):
        self.config = grid
        n_r, n_phi = grid.rings, grid.bearings
        radii = np.arange(1, n_r + 1) * grid.radius_m / n_r  # r_k = k R / N_r
        phis = 2.0 * np.pi * np.arange(n_phi) / n_phi  # phi_a = 2 pi a / N_phi
        r = np.repeat(radii, n_phi)
        phi = np.tile(phis, n_r)
        self.radii = r
        self.bearings = phi
        self.offsets = np.stack([r * np.cos(phi), r * np.sin(phi)], -1)
        self.headings = np.mod(phi + np.pi, 2.0 * np.pi)
        self.entry = (n_r - 1) * n_phi + np.arange(n_phi)
        diff = self.offsets[:, None, :] - self.offsets[None, :, :]
        self.dist = np.sqrt(np.sum(diff ** 2, -1))
        for arr in (self.radii, self.bearings, self.offsets, self.headings, self.entry,
                    self.dist):
            arr.setflags(write=False)

    @property
    def n_views(self) -> int:
        """Return the number of views V."""
        return self.offsets.shape[0]

    def positions(self, centre) -> np.ndarray:
        """Return the world coordinates (V, 2) of the views around a centre (2,)."""
        return np.asarray(centre, dtype=float) + self.offsets

    def nearest_view(self, centre, position) -> int:
        """Return the index of the view nearest to a world position (first on ties)."""
        d = np.sum((self.positions(centre) - np.asarray(position, dtype=float)) ** 2, -1)
        return int(np.argmin(d))
