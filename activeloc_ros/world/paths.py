"""
Shortest paths on an occupancy map's inflated grid: lengths and waypoints, cached per source.

The graph has a node per free cell of OccupancyMap.inflated and an edge to each of the 8
neighbours that is free: resolution to a side neighbour, sqrt(2) resolution to a diagonal one,
and a diagonal only where both side cells it passes between are free too (it touches them at
their shared corner: no corner cutting). One Dijkstra (scipy.sparse.csgraph) from a source
cell gives the lengths to every cell; the last `cache_size` of these trees are kept, so a
planner's hundreds of queries from the robot's cell cost one run.

A path between world points a and b runs a -> centre of a's cell -> grid path -> centre of b's
cell -> b, so its length |a - c_a| + D(c_a, c_b) + |c_b - b| (|a - b| when both lie in one
cell) is never below the straight line |a - b| (triangle inequality; D is at least the
centres' distance): a caller may rank candidates by the straight line and ask for the few it
needs. It is at most 8 % (1 / cos 22.5 deg) above the shortest path through the same cells.
Either end not free (OccupancyMap.free), or no path, is unreachable: length inf.
"""

import collections
import math
from typing import Optional

from activeloc_ros.world.occupancy import as_points
from activeloc_ros.world.occupancy import OccupancyMap
from activeloc_ros.world.occupancy import segments_blocked
import numpy as np
from scipy import sparse
from scipy.sparse import csgraph

# Floats per batch of trees in length_matrix (8 bytes each): bounds its memory to about 64 MB.
_MATRIX_BATCH_FLOATS = 1 << 23
# Path points tried at first from a kept waypoint; the window doubles while its last point is
# in sight. Trying every later point at once cost 1.3 s on a 3300-cell serpentine path.
_SHORTCUT_WINDOW = 16


def _grid_graph(free, node, resolution):
    """Return the 8-connected graph (N, N) of the free cells, each edge once (undirected)."""
    height, width = free.shape
    framed = np.pad(free, 1, constant_values=False)
    framed_node = np.pad(node, 1, constant_values=-1)

    def shifted(grid, dr, dc):
        return grid[1 + dr:height + 1 + dr, 1 + dc:width + 1 + dc]

    sources, targets, weights = [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        edge = free & shifted(framed, dr, dc)
        if dr and dc:
            edge &= shifted(framed, dr, 0) & shifted(framed, 0, dc)
        step = math.sqrt(2.0) * resolution if dr and dc else resolution
        sources.append(node[edge])
        targets.append(shifted(framed_node, dr, dc)[edge])
        weights.append(np.full(int(edge.sum()), step))
    count = int(free.sum())
    return sparse.csr_matrix(
        (np.concatenate(weights), (np.concatenate(sources), np.concatenate(targets))),
        shape=(count, count))


class GridPaths:
    """
    Path lengths and waypoints on an OccupancyMap's inflated grid (module docstring).

    Attributes: map (the OccupancyMap), cache_size.
    """

    def __init__(self, occupancy: OccupancyMap, cache_size: int = 32):
        """
        Build the grid graph of a map.

        :param occupancy: OccupancyMap; its inflated grid is the robot's.
        :param cache_size: how many source trees to keep (each holds 12 bytes per free cell).
        """
        if not isinstance(occupancy, OccupancyMap):
            raise ValueError(f'occupancy must be an OccupancyMap, got {type(occupancy).__name__}')
        if isinstance(cache_size, bool) or not isinstance(cache_size, int) or cache_size < 1:
            raise ValueError(f'cache_size must be an integer >= 1, got {cache_size!r}')
        self.map = occupancy
        self.cache_size = cache_size
        free = ~occupancy.inflated
        self._node = np.full(free.shape, -1, dtype=np.intp)
        self._node[free] = np.arange(int(free.sum()))
        self._cells = np.argwhere(free)  # (row, column) of each node
        graph = _grid_graph(free, self._node, occupancy.resolution)
        # Both directions stored once: csgraph would symmetrize an undirected graph per run.
        self._graph = (graph + graph.T).tocsr()
        self._trees = collections.OrderedDict()
        # The free components (one run, a few ms): connected() needs no Dijkstra.
        _, self._labels = csgraph.connected_components(self._graph, directed=False)

    def _ends(self, points):
        """Return the nodes (N,) of points (N, 2) (-1 where not free) and |point - centre| (N,)."""
        cells = self.map.world_to_cell(points)
        height, width = self.map.shape
        rows = np.clip(cells[:, 0], 0, height - 1)
        cols = np.clip(cells[:, 1], 0, width - 1)
        node = np.where(self.map.free(points), self._node[rows, cols], -1)
        offset = np.linalg.norm(points - self.map.cell_to_world(cells), axis=-1)
        return node, offset

    def _source(self, source):
        """Return a source point (2,) checked, its node (-1: not free) and |point - centre|."""
        src = as_points('source', source)
        if src.shape != (2,):
            raise ValueError(f'source must have shape (2,), got {src.shape}')
        (node,), (offset,) = self._ends(src[None])
        return src, int(node), float(offset)

    def _tree(self, node, limit=math.inf, cached_only=False):
        """
        Return (lengths (N,), predecessors (N,)) from a node, complete within `limit` m.

        A cached tree serves when it was grown at least as far (a tree grown to a limit has
        the exact lengths of every node within it, inf beyond). cached_only: return the
        cached tree whatever its limit, or None.
        """
        entry = self._trees.get(node)
        if entry is not None and (cached_only or entry[0] >= limit):
            self._trees.move_to_end(node)
            return entry[1]
        if cached_only:
            return None
        tree = csgraph.dijkstra(self._graph, directed=True, indices=node,
                                return_predecessors=True, limit=limit)
        self._trees[node] = (limit, tree)
        self._trees.move_to_end(node)
        if len(self._trees) > self.cache_size:
            self._trees.popitem(last=False)  # the least recently used
        return tree

    def lengths(self, source, targets, limit=None) -> np.ndarray:
        """
        Return the path lengths in m from a source to many targets (inf where unreachable).

        One Dijkstra from the source's cell, cached: later calls from the same cell are a
        look-up. Each length is at least the straight line.

        :param source: (2,) world point.
        :param targets: (..., 2) world points.
        :param limit: grow the tree only this far (m, between cell centres): a target
            farther away may be inf, as an unreachable one (a caller ranking by the straight
            line knows it is at least the limit). None: the whole map.
        :return: (...,) lengths.
        """
        src, src_node, src_offset = self._source(source)
        tgt = as_points('targets', targets)
        shape = tgt.shape[:-1]
        tgt = tgt.reshape(-1, 2)
        out = np.full(len(tgt), np.inf)
        if src_node < 0:
            return out.reshape(shape)
        node, offset = self._ends(tgt)
        ok = node >= 0
        grown = math.inf if limit is None else float(limit)
        out[ok] = src_offset + self._tree(src_node, grown)[0][node[ok]] + offset[ok]
        same = node == src_node
        out[same] = np.linalg.norm(tgt[same] - src, axis=-1)
        return out.reshape(shape)

    def prepare(self, source) -> bool:
        """
        Grow the whole tree from a source's cell into the cache, unless it is there already.

        What the next queries from `source` need, grown ahead (World.prepare).

        :param source: (2,) world point.
        :return: whether the source is free (a tree is cached for it).
        """
        _, node, _ = self._source(source)
        if node < 0:
            return False
        self._tree(node)
        return True

    def connected(self, source, targets) -> np.ndarray:
        """
        Return whether each target is reachable from source at all (same free component).

        Exactly where lengths(source, targets) is finite, without a Dijkstra: a caller that
        grew a tree only to a limit tells a goal beyond it from an unreachable one.

        :param source: (2,) world point.
        :param targets: (..., 2) world points.
        :return: (...,) bool.
        """
        src = as_points('source', source)
        tgt = as_points('targets', targets)
        shape = tgt.shape[:-1]
        (src_node,), _ = self._ends(src.reshape(1, 2))
        node, _ = self._ends(tgt.reshape(-1, 2))
        if src_node < 0:
            return np.zeros(shape, dtype=bool)
        ok = (node >= 0) & (self._labels[np.maximum(node, 0)] == self._labels[src_node])
        return ok.reshape(shape)

    def nearest_lengths(self, sources, targets) -> np.ndarray:
        """
        Return, per target, the path length in m from the nearest of many sources (inf: none).

        One multi-source Dijkstra (outside the cache). The lengths run from the sources' cell
        centres: each is at most sqrt(2) / 2 cell shorter than from the source itself.

        :param sources: (S, 2) world points (those not free are left out).
        :param targets: (..., 2) world points.
        :return: (...,) lengths.
        """
        src = as_points('sources', sources).reshape(-1, 2)
        tgt = as_points('targets', targets)
        shape = tgt.shape[:-1]
        tgt = tgt.reshape(-1, 2)
        out = np.full(len(tgt), np.inf)
        nodes, _ = self._ends(src)
        nodes = np.unique(nodes[nodes >= 0])
        if nodes.size == 0:
            return out.reshape(shape)
        dist = csgraph.dijkstra(self._graph, directed=True, indices=nodes, min_only=True)
        node, offset = self._ends(tgt)
        ok = node >= 0
        out[ok] = dist[node[ok]] + offset[ok]
        return out.reshape(shape)

    def length(self, a, b) -> float:
        """
        Return the path length in m from a to b (inf where unreachable).

        :param a: (2,) world point, the source (its tree is cached).
        :param b: (2,) world point.
        """
        b = as_points('b', b)
        if b.shape != (2,):
            raise ValueError(f'b must have shape (2,), got {b.shape}')
        return float(self.lengths(a, b[None])[0])

    def length_matrix(self, points) -> np.ndarray:
        """
        Return the symmetric matrix (N, N) of path lengths in m between points (inf: unreachable).

        One Dijkstra per distinct free cell among the points, in batches and outside the cache
        (so a global plan's few hundred sources do not evict the robot's tree).

        :param points: (N, 2) world points.
        :return: (N, N) lengths, 0 on the diagonal of free points.
        """
        p = as_points('points', points)
        if p.ndim != 2:
            raise ValueError(f'points must have shape (N, 2), got {p.shape}')
        n = len(p)
        out = np.full((n, n), np.inf)
        node, offset = self._ends(p)
        ok = np.flatnonzero(node >= 0)
        sources = np.unique(node[ok])
        batch = max(1, _MATRIX_BATCH_FLOATS // max(1, self._graph.shape[0]))
        for start in range(0, len(sources), batch):
            chunk = sources[start:start + batch]
            dist = csgraph.dijkstra(self._graph, directed=True, indices=chunk)
            rows = ok[np.isin(node[ok], chunk)]
            tree = np.searchsorted(chunk, node[rows])
            out[np.ix_(rows, ok)] = (offset[rows, None] + dist[tree][:, node[ok]]
                                     + offset[None, ok])
        same = (node[:, None] == node[None, :]) & (node[:, None] >= 0)
        straight = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
        out[same] = straight[same]
        # Both trees give a pair's length, summed in different orders: keep one, exactly.
        return np.minimum(out, out.T)

    def waypoints(self, a, b) -> Optional[np.ndarray]:
        """
        Return the robot's K waypoints from a to b as (K, 2), or None where b is unreachable.

        The grid path a -> cell centres -> b, shortened: from each kept point, the next is the
        farthest later one whose straight segment is free on the inflated grid, among the
        points tried (16 at first, then windows of doubling size while the last point tried
        is in sight). The first is a and the last b, exactly; the polyline is never longer
        than length(a, b).

        :param a: (2,) world point.
        :param b: (2,) world point.
        :return: (K, 2) world points, K >= 2, or None.
        """
        a, b = as_points('a', a), as_points('b', b)
        if a.shape != (2,) or b.shape != (2,):
            raise ValueError(f'a and b must have shape (2,), got {a.shape} and {b.shape}')
        (node_a, node_b), _ = self._ends(np.stack([a, b]))
        if node_a < 0 or node_b < 0:
            return None
        if node_a == node_b:
            return np.stack([a, b])
        # A tree grown to a limit for the decision usually holds the goal already.
        dist, predecessors = self._tree(node_a, cached_only=True) or (None, None)
        if dist is None or not np.isfinite(dist[node_b]):
            dist, predecessors = self._tree(node_a)
        if not np.isfinite(dist[node_b]):
            return None
        chain = [node_b]
        while chain[-1] != node_a:
            chain.append(predecessors[chain[-1]])
        centres = self._cells[chain[::-1]][:, ::-1] + 0.5  # grid coordinates, exact
        grid = np.concatenate([self.map.world_to_grid(a[None]), centres,
                               self.map.world_to_grid(b[None])])
        keep = self._shortcut(grid)
        world = self.map.grid_to_world(grid[keep])
        world[0], world[-1] = a, b
        return world

    def _shortcut(self, grid):
        """Return the indices of the points (K, 2) kept by the farthest-free-segment rule."""
        keep, last = [0], len(grid) - 1
        while keep[-1] < last:
            i = keep[-1]
            # The segment to the next point is clear: both lie in one cell, or in two
            # neighbours joined by an edge of the graph (both free, and no corner cut).
            best, low, width = i + 1, i + 1, _SHORTCUT_WINDOW
            while low <= last:
                high = min(last, low + width - 1)
                later = grid[low:high + 1]
                clear = ~segments_blocked(self.map.inflated,
                                          np.broadcast_to(grid[i], later.shape), later)
                visible = np.flatnonzero(clear)
                if visible.size:
                    best = max(best, low + int(visible[-1]))
                if not clear[-1]:
                    break  # the window ends out of sight: the points beyond are not tried
                low, width = high + 1, 2 * width
            keep.append(best)
        return keep
