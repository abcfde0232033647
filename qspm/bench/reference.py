"""Near-optimal reference paths for the benchmarks: grid geodesics, then any-angle shortening.

A conservative coarse copy of A3 (a coarse cell is kept only if every fine cell in it is in
A3) carries a 26-connected graph with Euclidean edge lengths; scipy's Dijkstra gives the
shortest grid path from one source to every cell at once, so Ex1 needs one run and Ex2 one
per start point. The grid path is then shortened greedily (jump to the farthest vertex the
straight segment reaches inside A3) and certified like any plan. Its length bounds how far
the paper's k = 2 heuristic is from the true shortest path inside A3.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph

from planner.aspect import Aspect
from planner.planners.geodesic import shorten_path
from planner.screen import GridScreen


class GeodesicReference:
    """Shortest paths on a coarsened A3 grid (factor cells per side)."""

    def __init__(self, aspect: Aspect, screen: GridScreen, factor: int = 2) -> None:
        self.aspect = aspect
        self.screen = screen
        self.factor = factor
        m = aspect.mask
        f = factor
        shape = tuple(s // f for s in m.shape)
        blocks = m[: shape[0] * f, : shape[1] * f, : shape[2] * f].reshape(shape[0], f, shape[1], f, shape[2], f)
        coarse = blocks.all(axis=(1, 3, 5))
        self.shape = shape
        self.node_of = -np.ones(shape, dtype=np.int64)
        cells = np.argwhere(coarse)
        self.node_of[tuple(cells.T)] = np.arange(len(cells))
        self.cells = cells
        # Coarse cell centre in joint space: the centre of its fine block.
        self.centres = aspect.lower + (cells * f + (f - 1) / 2) * aspect.resolution
        rows, cols, weights = [], [], []
        for off in itertools.product((-1, 0, 1), repeat=3):
            if off <= (0, 0, 0):
                continue  # each undirected edge once
            nb = cells + np.array(off)
            ok = np.all((nb >= 0) & (nb < np.array(shape)), axis=1)
            ids = np.full(len(cells), -1)
            ids[ok] = self.node_of[tuple(nb[ok].T)]
            good = ids >= 0
            rows.append(np.flatnonzero(good))
            cols.append(ids[good])
            weights.append(np.full(int(good.sum()), math.sqrt(sum(o * o for o in off)) * f * aspect.resolution))
        r, c, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(weights)
        self.graph = sparse.coo_matrix((w, (r, c)), shape=(len(cells), len(cells))).tocsr()

    def nearest_node(self, q: np.ndarray) -> int:
        """The coarse node nearest q that q sees by a straight segment inside A3."""
        d = np.linalg.norm(self.centres - q, axis=1)
        for k in np.argsort(d)[:64]:
            if self.screen.paths_inside(np.stack([q, self.centres[k]])[None])[0]:
                return int(k)
        return int(np.argmin(d))

    def tree(self, source_q: np.ndarray) -> tuple[int, np.ndarray]:
        """Dijkstra from the node nearest source_q: (source node, predecessors)."""
        src = self.nearest_node(source_q)
        _, pred = csgraph.dijkstra(self.graph, directed=False, indices=src, return_predecessors=True)
        return src, pred

    def path(self, tree: tuple[int, np.ndarray], source_q: np.ndarray, target_q: np.ndarray) -> np.ndarray | None:
        """Raw grid polyline source_q -> target_q along the tree, or None if unreachable."""
        src, pred = tree
        node = self.nearest_node(target_q)
        chain = [node]
        while node != src:
            node = int(pred[node])
            if node < 0:
                return None
            chain.append(node)
        return np.vstack([source_q, self.centres[chain[::-1]], target_q])

    def shorten(self, pts: np.ndarray) -> np.ndarray:
        return shorten_path(self.screen, pts)
