"""The planner's last stage: a certified path fitted into its execution tube. The path
itself if its tube certifies; else a detour through the cells that leave a tube's room
(Aspect.deep), joined to the ends within their tapers; else the path alone. A goal without
room to settle in A3 is refused with the nearest one that has it."""

from __future__ import annotations

import itertools
import math
import threading
import time
from collections.abc import Callable

import numpy as np

from planner.aspect import Aspect
from planner.certify import Certificate, Certifier
from planner.outcome import PlanRequest, PlanResult, failure, with_step
from planner.tube import Tube
from planner.tube_entry import ENTRY_REACH, EntrySearch
from planner.validity import ValidityChecker

ENTRY_TRIES = 32  # the nearest deep cells tried, each one straight segment certified in the tube
GOAL_HINT_TRIES = 16  # cell centres tried for a goal with room to settle, nearest first
ESCAPE_DEG = 2.0  # an escape leg's length: where the taper has grown to most of a tube
ESCAPE_DIRECTIONS = 64
ESCAPE_TRIES = 4


def _sphere(n: int) -> np.ndarray:
    """n unit vectors spread evenly over the sphere (a Fibonacci lattice)."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    rxy = np.sqrt(1.0 - z * z)
    return np.stack([rxy * np.cos(phi), rxy * np.sin(phi), z], axis=1)


class TubeFitting:
    """The tube step of one planner: `deep` gives the planner over Aspect.deep (made on first use)."""

    def __init__(
        self, tube: Tube, certifier: Certifier, checker: ValidityChecker, aspect: Aspect, deep: Callable[[], object]
    ) -> None:
        self.tube, self.certifier, self.checker, self.aspect = tube, certifier, checker, aspect
        self._deep = deep
        self._entries: EntrySearch | None = None
        self._lock = threading.Lock()

    @property
    def deep(self):
        return self._deep()

    def certify_tube(self, wp: np.ndarray) -> Certificate:
        along, radius = self.tube.along(wp)
        return self.certifier.certify(along, radius)

    def in_tube(self, req: PlanRequest, found: PlanResult) -> PlanResult:
        t0 = time.perf_counter()
        cert = self.certify_tube(found.waypoints)
        if cert.ok:
            return with_step(found, found.waypoints, found.morphology, cert, t0)
        detour = self._detour(req, found, t0)
        return detour if detour is not None else found

    def goal_room(self, goal: np.ndarray) -> PlanResult | None:
        """As the device comes to rest at its goal it may stray from its curve by up to the
        tube's goal room (Tube.goal_room: the execution monitor's limit, an encoder step and the
        chord): every state that near the goal must be certified in A3, or the device may end
        outside it. The error's hint is the nearest cell centre that leaves that room."""
        ball = np.array([self.tube.goal_room])
        cert = self.certifier.certify(goal[None, :], ball)
        if cert.ok:
            return None
        return failure(
            "GOAL_NEAR_BOUNDARY",
            f"the goal leaves the device no room to settle: it may stray up to {math.degrees(self.tube.goal_room):.3f} "
            f"deg as it comes to rest there, and not all states that near are certified in A3 ({cert.failure}); "
            "it could come to rest outside A3",
            self._goal_with_room(goal, ball),
        )

    def _goal_with_room(self, goal: np.ndarray, ball: np.ndarray) -> list[float] | None:
        """The nearest certified cell centre (of the GOAL_HINT_TRIES nearest within ENTRY_REACH
        cells) whose ball certifies, else the nearest deep cell centre there (always room)."""
        a = self.aspect
        cells = self._cells_near(goal)
        centres = a.centre(cells[a.certified_flat[np.ravel_multi_index(cells.T, a.shape)]])
        for c in centres[np.argsort(np.linalg.norm(centres - goal, axis=1))][:GOAL_HINT_TRIES]:
            if self.certifier.certify(c[None, :], ball).ok:
                return c.tolist()
        deep = centres[self.deep.screen.inside(centres)]
        return deep[np.argmin(np.linalg.norm(deep - goal, axis=1))].tolist() if len(deep) else None

    def _detour(self, req: PlanRequest, found: PlanResult, t0: float) -> PlanResult | None:
        """A path through Aspect.deep between entries near the two ends, certified in the tube."""
        start, goal = found.waypoints[0], found.waypoints[-1]
        head = self._entry(start, (start, goal))
        tail = None if head is None else self._entry(goal, (start, goal))
        if head is None or tail is None:
            return None
        left = req.timeout - (time.perf_counter() - t0) - found.wall_ms / 1e3
        if left <= 0:
            return None
        inner = self.deep.plan_path(
            PlanRequest(head[-1], tail[-1], "auto", req.metric, min(left, req.timeout), req.seed)
        )
        if not inner.ok:
            return None
        wp = np.vstack([head[:-1], inner.waypoints, tail[::-1][1:]])
        keep = np.ones(len(wp), dtype=bool)
        keep[1:] = np.any(wp[1:] != wp[:-1], axis=1)
        wp = wp[keep]
        cert = self.certify_tube(wp)
        return with_step(found, wp, inner.morphology, cert, t0) if cert.ok else None

    def _entry(self, q: np.ndarray, ends: tuple[np.ndarray, np.ndarray]) -> np.ndarray | None:
        """A polyline from the end q into Aspect.deep (q first, a deep point last) certified in
        the tube as the move from ends[0] to ends[1] will have it: [q] if q's cell is deep; else
        the first that certifies of: a straight segment to one of the ENTRY_TRIES nearest deep
        cell centres within ENTRY_REACH cells, one of the grid paths EntrySearch finds there,
        and the same after an escape leg away from ∂A3 (_escapes); None if none does."""
        if self.deep.screen.point_inside(*q.tolist()):
            return q[None, :]
        entry = next(self._entries_from(q, np.empty((0, 3)), ends, ENTRY_TRIES), None)
        if entry is not None:
            return entry
        for p in self._escapes(q):  # first away from ∂A3, then into the deep cells
            leg = np.vstack([q, p])
            if not self.certifier.certify(*self.tube.along(leg, ends=ends)).ok:
                continue
            if self.deep.screen.point_inside(*p.tolist()):
                return leg
            entry = next(self._entries_from(p, q[None, :], ends, ENTRY_TRIES // 4), None)
            if entry is not None:
                return entry
        return None

    def _entries_from(self, p: np.ndarray, before: np.ndarray, ends, tries: int):
        """The polylines `before` + p -> a deep point that certify in the move's tube: straight
        to the `tries` nearest deep cell centres within ENTRY_REACH cells, then EntrySearch's."""
        centres = self.aspect.centre(self._cells_near(p))
        centres = centres[self.deep.screen.inside(centres)]
        order = np.argsort(np.linalg.norm(centres - p, axis=1))[:tries]
        straight = (np.vstack([p, c]) for c in centres[order])

        def searched():  # the search runs only once every straight entry failed
            yield from self.entry_search.paths(p, self.tube.slope, self.tube.radius)

        for poly in itertools.chain(straight, searched()):
            whole = np.vstack([before, poly])
            if self.certifier.certify(*self.tube.along(whole, ends=ends)).ok:
                yield whole

    def _cells_near(self, q: np.ndarray) -> np.ndarray:
        """The grid cells (N, 3) within ENTRY_REACH cells of q's on every axis, inside the grid:
        where an end looks for a way into the deep cells, or a goal for one with room."""
        a = self.aspect
        r = np.arange(-ENTRY_REACH, ENTRY_REACH + 1)
        cells = a.index_of(q)[0] + np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1).reshape(-1, 3)
        return cells[np.all((cells >= 0) & (cells < np.array(a.shape)), axis=1)]

    def _escapes(self, q: np.ndarray) -> np.ndarray:
        """Points ESCAPE_DEG from q in the ESCAPE_TRIES directions (of a spread of ESCAPE_DIRECTIONS)
        whose states are the farthest from ∂A3 by the exact check (clearance beyond the margin in
        units of 10 mm, η beyond its threshold in units of 0.1: the smaller), best first: where
        ∂A3 is near an end, a tube grows fastest along the steepest way out."""
        pts = q + math.radians(ESCAPE_DEG) * _sphere(ESCAPE_DIRECTIONS)
        seeds, found = self.aspect.seeds(pts)
        pts, seeds = pts[found], seeds[found]
        if not len(pts):
            return pts
        r, assembled = self.checker.kin.fk_newton(pts, seeds)
        ev = self.checker.evaluate(pts, r, assembled, exact_clearance=True)
        g = self.checker.geometry
        slack = np.minimum((ev.clearance_mm - g.margin_mm) / 10.0, (ev.eta - g.eta_threshold) / 0.1)
        slack = np.where(ev.reasons == 0, slack, -np.inf)
        order = np.argsort(-slack)[:ESCAPE_TRIES]
        return pts[order[np.isfinite(slack[order])]]

    @property
    def entry_search(self) -> EntrySearch:
        """Grid paths into the deep cells (made on first use)."""
        deep = self.deep
        with self._lock:
            if self._entries is None:
                self._entries = EntrySearch(self.aspect, deep.aspect.certified_flat)
            return self._entries
