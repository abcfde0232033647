"""The time-optimal planner for resets: descent of a motion-time distance field to Q_C.

Motion time of a joint path under per-joint speed limits is governed by the slowest joint:
a segment takes max_j |dq_j| / v_max (plus its ramps), the L-inf metric. On the A3 grid with
26-connectivity every neighbour step costs exactly one cell of L-inf travel, so the
time-cost distance field is a breadth-first search over the 26 neighbours: dist(cell) x
resolution / v_max is the least motion time from that cell to Q_C inside A3 (on the grid).
Two fields: the plain one is the bound a reset is measured against; planning uses one
whose diagonal steps never cut a corner (every cell of the box a step spans is in A3),
because a straight diagonal between two A3 centres can pass through a cell outside A3,
where the exact checker finds a collision. Both are built once per geometry and kept
beside the aspect's cache.

A query descends the field (one compiled loop: each step to a neighbour one level lower,
among those the one farthest from A3's boundary, then nearest the goal: every such path is
least-time, and this one keeps away from dA3 where it can), then shortens the cell path
any-angle inside A3 less its boundary layer (the exact certifier passes such paths
quickly and surely), or inside A3 itself. A straight segment's L-inf length never exceeds
the L-inf length of the steps it replaces, so shortening never makes the path slower. The
pipeline certifies it like any path. Goals other than Q_C are searched on the same grid and
metric by planner/planners/gridsearch.py (weighted A* in a corridor found on a coarse grid).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterator
from functools import cached_property

import numpy as np
from numba import njit

from planner.aspect import NEIGHBOUR_OFFSETS, Aspect
from planner.derived import load_or_make
from planner.kernels.astar import free_step
from planner.planners.base import Path, PathPlanner, PlanningSpace, SearchQuery, linf_length
from planner.planners.fields import UNREACHED, PaddedBox
from planner.planners.geodesic import collinear_pruned, shorten_path
from planner.planners.gridsearch import GridSearch
from planner.screen import GridScreen

FIELD_FORMAT = 1
CLEAR_CAP = 3  # cells: beyond this far from dA3 the descent no longer prefers one cell to another
# What a via point costs in L-inf travel: a synchronized move comes to rest there, and each
# extra rest-to-rest segment takes one more v/a of ramps, the time of v^2/a of travel. With
# the default drives at the Table A3 limits (6.79 deg/s, 129 deg/s^2) that is 0.36 deg; the
# ranking below needs only its order of magnitude.
VIA_COST_RAD = math.radians(0.4)


class TimeField(PaddedBox):
    """26-connected BFS levels (cells of L-inf travel) from one goal cell over A3."""

    def __init__(
        self, aspect: Aspect, goal_q: np.ndarray, dist: np.ndarray | None = None, corners: bool = True
    ) -> None:
        """corners=True: steps must not cut corners (planning); False: the plain bound.
        `dist`: levels loaded from the cache (else searched)."""
        super().__init__(aspect)
        self.corners = corners
        self.goal_q = np.asarray(goal_q, dtype=float)
        self.offsets = (NEIGHBOUR_OFFSETS @ self.strides).astype(np.int64)
        self.box = _box_offsets(self.strides) if corners else np.zeros((26, 0), dtype=np.int64)
        if dist is None:
            goal = self.lin(self.goal_q)
            if goal is None:
                raise ValueError("the goal is not in A3")
            dist = self.bfs(goal, self.offsets, self.box if corners else None, dtype=np.int16)
        elif dist.shape != self.inside.shape:
            raise ValueError("the cached field does not fit this aspect's box")
        self.dist = dist

    @cached_property
    def clear(self) -> np.ndarray:
        """Cells to the nearest cell outside A3 (chessboard), capped: the descent's tie-break
        and the inner screen's mask. Only the planning field needs it, so it is made on first
        use (two threads doing so at once get the same array), once per grid (cached)."""

        def make() -> dict[str, np.ndarray]:
            from scipy.ndimage import distance_transform_cdt

            clear = distance_transform_cdt(self.inside.reshape(self.shape), metric="chessboard")
            return {"clear": np.minimum(clear, CLEAR_CAP).astype(np.int8).reshape(-1)}

        return load_or_make(self.aspect, "time-clearance", make, CLEAR_CAP)["clear"]

    def levels(self, q: np.ndarray) -> int | None:
        """Cells of L-inf travel from q's cell to the goal, or None outside the field."""
        lin = self.lin(q)
        if lin is None or self.dist[lin] == UNREACHED:
            return None
        return int(self.dist[lin])

    def bound_rad(self, q: np.ndarray) -> float | None:
        """The field's least L-inf joint travel from q to the goal (rad): levels x resolution."""
        n = self.levels(q)
        return None if n is None else n * self.aspect.resolution

    def cell_path(self, start_q: np.ndarray) -> np.ndarray | None:
        """Centres of a descent path start -> goal (each step one level down)."""
        lin = self.lin(start_q)
        if lin is None or self.dist[lin] == UNREACHED:
            return None
        goal_idx = self.aspect.index_of(self.goal_q[None])[0] - self.lo
        path = _descend(
            self.dist, self.clear, self.inside, lin, self.offsets, self.box, self.strides, goal_idx.astype(np.int64)
        )
        return self.centres(path)

    # ----- cache ---------------------------------------------------------------------------
    @classmethod
    def load_or_build(cls, aspect: Aspect, geometry, goal_q: np.ndarray, corners: bool = True) -> TimeField:
        """Mapped from the cache of this grid and goal (planner/derived.py), else searched and saved."""
        goal_q = np.asarray(goal_q, dtype=float)

        def make() -> dict[str, np.ndarray]:
            return {"dist": cls(aspect, goal_q, corners=corners).dist}

        dist = load_or_make(aspect, "time-field", make, FIELD_FORMAT, goal_q.tolist(), corners)["dist"]
        return cls(aspect, goal_q, dist, corners)


def _box_offsets(strides: np.ndarray) -> np.ndarray:
    """Per neighbour offset: the linear offsets of the other cells of the box it spans (its
    nonzero components taken in every proper subset), 0-padded to 6."""
    out = np.zeros((len(NEIGHBOUR_OFFSETS), 6), dtype=np.int64)
    for d, off in enumerate(NEIGHBOUR_OFFSETS):
        axes = np.flatnonzero(off)
        subs = []
        for mask in range(1, (1 << len(axes)) - 1):
            sub = np.zeros(3, dtype=np.int64)
            for bit, ax in enumerate(axes):
                if mask >> bit & 1:
                    sub[ax] = off[ax]
            subs.append(int(sub @ strides))
        out[d, : len(subs)] = subs
    return out


@njit(cache=True)
def _descend(dist, clear, inside, start, offsets, box, strides, goal_idx):
    """Steps one level down (never cutting a corner), each to the candidate farthest from dA3
    (capped), then nearest the goal cell (ties: first)."""
    n = int(dist[start])
    out = np.empty(n + 1, dtype=np.int64)
    out[0] = start
    cur = start
    for k in range(1, n + 1):
        want = dist[cur] - 1
        best, best_d = -1, 1e300
        for di in range(offsets.shape[0]):
            c = cur + offsets[di]
            if dist[c] == want and free_step(inside, cur, di, box):
                i, rem = c // strides[0], c % strides[0]
                j, m = rem // strides[1], rem % strides[1]
                d = (i - goal_idx[0]) ** 2 + (j - goal_idx[1]) ** 2 + (m - goal_idx[2]) ** 2 - 1e6 * clear[c]
                if d < best_d:
                    best, best_d = c, d
        out[k] = best
        cur = best
    return out


class TimeFieldPlanner(PathPlanner):
    """Resets (goal Q_C) by descent of the cached time field; other goals by A* on the grid."""

    name = "timefield"
    failure_message = "no least-time grid path"

    def __init__(self, space: PlanningSpace) -> None:
        super().__init__(space)
        self._field: TimeField | None = None
        self._search: GridSearch | None = None
        self._inner: GridScreen | None = None
        self._lock = threading.Lock()

    def field(self) -> TimeField:
        with self._lock:  # built (or loaded) once, by whichever thread needs it first
            return self._field_unlocked()

    def _field_unlocked(self) -> TimeField:
        if self._field is None:
            self._field = TimeField.load_or_build(self.space.aspect, self.space.geometry, self.space.home)
        return self._field

    def warm_up(self) -> None:
        f = self.field()
        q = self.space.home + np.radians([3.0, -3.0, 3.0])
        f.cell_path(q)
        self._raw(SearchQuery(self.space.home, q, "time"))  # compiles A*, allocates this thread's buffers
        self.inner_screen()

    def _raw(self, query: SearchQuery) -> np.ndarray | None:
        if np.allclose(query.qf, self.space.home):
            cells = self.field().cell_path(query.q0)
        else:  # another goal: A* on the same grid, in the same metric
            with self._lock:
                if self._search is None:
                    f = self._field_unlocked()
                    self._search = GridSearch(f, f.box)
            cells = self._search.cell_path(query.q0, query.qf)
        return None if cells is None else np.vstack([query.q0, cells, query.qf])

    def inner_screen(self):
        """The grid screen of A3 less its boundary layer (cells all of whose 26 neighbours
        are in A3), built on first use."""
        with self._lock:
            if self._inner is None:
                f = self._field_unlocked()

                def inner_cells() -> np.ndarray:
                    keep = np.flatnonzero(f.clear >= 2)
                    ijk = np.stack(np.unravel_index(keep, f.shape), axis=1) + f.lo
                    return np.ravel_multi_index(tuple(ijk.T), self.space.aspect.shape)

                self._inner = GridScreen(self.space.aspect, cells=inner_cells, name="inner")
            return self._inner

    def solve(self, query: SearchQuery, deadline: float) -> Path | None:
        return next(self.proposals(query, deadline), None)

    def proposals(self, query: SearchQuery, deadline: float) -> Iterator[Path]:
        """The cell path shortened inside A3 less its boundary layer (which the exact
        certifier passes quickly and surely) and inside A3 itself (closer to dA3, often with
        fewer via points), least motion time first, then the raw cell path. One descent (or
        A* search) for all three."""
        raw = self._raw(query)
        if raw is None:
            return
        shortened = [shorten_path(self.inner_screen(), raw), shorten_path(self.space.screen, raw)]
        for wp in sorted(shortened, key=motion_cost):  # stable: the inner one on a tie
            yield Path(wp, "timefield")
        yield Path(collinear_pruned(raw), "timefield")


def motion_cost(wp: np.ndarray) -> float:
    """A path's motion time in units of L-inf travel: its L-inf length plus the ramps of
    every via point (VIA_COST_RAD each)."""
    return linf_length(wp) + VIA_COST_RAD * (len(wp) - 2)
