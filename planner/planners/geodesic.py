"""The grid geodesic: the complete safety net behind the sampling planner.

A face-connected BFS distance field over A3 from the goal; descending it from any start
gives a cell path to the goal (A3 is face-connected by construction), which is shortened
any-angle inside A3. For the reset goal Q_C the field is computed once per process.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator

import numpy as np

from planner.aspect import Aspect
from planner.derived import load_or_make
from planner.kernels.flood import descend
from planner.planners.base import Path, PathPlanner, PlanningSpace, SearchQuery
from planner.planners.fields import PaddedBox
from planner.screen import GridScreen


class GeodesicPlanner(PathPlanner):
    name = "geodesic"
    failure_message = "no path passed certification"

    def __init__(self, space: PlanningSpace) -> None:
        super().__init__(space)
        self._home_field: GridField | None = None
        self._lock = threading.Lock()

    def warm_up(self) -> None:
        self._field(self.space.home)

    def precomputed_for(self, query: SearchQuery) -> bool:
        """Only Q_C's field is kept, once built (warm_up builds it)."""
        return self._home_field is not None and query.qf.tolist() == self.space.home.tolist()

    def _field(self, goal: np.ndarray) -> GridField:
        if not np.allclose(goal, self.space.home):
            return GridField(self.space.aspect, goal)
        with self._lock:  # built once, by whichever thread needs it first
            if self._home_field is None:
                self._home_field = GridField(self.space.aspect, self.space.home, cached=True)
            return self._home_field

    def _raw(self, query: SearchQuery) -> np.ndarray | None:
        cells = self._field(query.qf).cell_path(query.q0)
        return None if cells is None else np.vstack([query.q0, cells, query.qf])

    def solve(self, query: SearchQuery, deadline: float) -> Path | None:
        return next(self.proposals(query, deadline), None)

    def proposals(self, query: SearchQuery, deadline: float) -> Iterator[Path]:
        """The shortened cell path, then the raw one (collinear points merged): slower, but
        through cell centres. One descent for both."""
        raw = self._raw(query)
        if raw is not None:
            yield Path(shorten_path(self.space.screen, raw), "geodesic")
            yield Path(collinear_pruned(raw), "geodesic")


def shorten_path(screen: GridScreen, pts: np.ndarray, reach: int = 400) -> np.ndarray:
    """Greedy any-angle shortening inside A3 (grid check): from each kept vertex jump to the
    farthest of the next `reach` vertices that a straight segment reaches (compiled)."""
    return np.asarray(pts)[screen.shortcut(pts, reach)]


class GridField(PaddedBox):
    """Face-connected BFS distance (in cells) from one goal cell over A3.

    A3 is face-connected by construction, so every A3 cell has a finite distance: descending
    the field from any start gives a grid path to the goal. This is the complete safety net
    behind the sampling planner, and for the reset goal Q_C it is computed once.
    """

    def __init__(self, aspect: Aspect, goal_q: np.ndarray, cached: bool = False) -> None:
        super().__init__(aspect)
        self.offsets = np.concatenate([self.strides, -self.strides])
        goal = self.lin(goal_q)
        if goal is None:
            raise ValueError("the goal is not in A3")
        if cached:  # a field kept for the process's life (Q_C's): mapped from the cache
            self.dist = load_or_make(aspect, "geodesic-field", lambda: {"dist": self.bfs(goal, self.offsets)}, goal)[
                "dist"
            ]
        else:
            self.dist = self.bfs(goal, self.offsets)
        self.goal_q = goal_q

    def cell_path(self, start_q: np.ndarray) -> np.ndarray | None:
        """Joint-space centres of a shortest face-connected cell path start -> goal."""
        lin = self.lin(start_q)
        if lin is None or self.dist[lin] < 0:
            return None
        return self.centres(descend(self.dist, self.offsets, lin))  # compiled: the descent is per step


def collinear_pruned(pts: np.ndarray) -> np.ndarray:
    """Drop interior points of straight runs (the cell path moves along one axis at a time)."""
    if len(pts) <= 2:
        return pts
    d = np.diff(pts, axis=0)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    keep = np.concatenate([[True], np.abs(np.sum(d[1:] * d[:-1], axis=1) - 1) > 1e-9, [True]])
    return pts[keep]
