"""The execution tube: how far from a path the device may be while it runs it, as the
certifier checks it (Certifier.certify(waypoints, tube=...)).

A path is certified with a radius at every waypoint: every state within that L2 distance
of the path is in A3 with the full margin. Along the move the radius is what execution can
deviate by (motion/budget.py says what it is made of and how it was measured).
At the two ends it narrows:
- at the start the device is at rest where it was measured, and a reset must work from
  wherever that is, ∂A3 included: a radius ρ around a start on ∂A3 reaches outside A3,
  so none is asked for there. The radius grows with the distance d from the start as
  slope * d (the path must head away from ∂A3 at least that fast);
- at the goal the device settles within `goal_radius` (its final tolerance and one encoder
  step), then the radius grows as slope * d from there;
- where ∂A3 bends around the start so that no tube can grow from it, `start_exempt` moves
  the taper's start that far along: within it only the curve is certified.
Between waypoints the certifier takes the larger radius of a segment's two ends, so the
tapers are laid out as waypoints whose distances from the end grow by TAPER_RATIO each.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planner.polyline import segment_distance

TAPER_RATIO = 1.25  # between consecutive taper waypoints: the taper's slope is kept within this factor
TAPER_MIN = math.radians(0.001)  # the first taper waypoint's distance from its end


@dataclass(frozen=True)
class Tube:
    """The tube a path is certified in: `radius` (rad) along the move, narrowing to 0 at the
    start and to `goal_radius` at the goal with `slope` (radius per rad of distance)."""

    radius: float
    goal_radius: float = 0.0
    slope: float = 0.5
    room: float | None = None  # the ball a goal must leave in A3 (rad; None: goal_radius)
    start_exempt: float = 0.0  # within this distance of the start, the curve alone (then the taper)

    @property
    def goal_room(self) -> float:
        """The radius of the ball around a goal that must be certified: what the device may
        stray by while it comes to rest there (planner refuses a goal without it)."""
        return self.goal_radius if self.room is None else self.room

    def __post_init__(self) -> None:
        if not (math.isfinite(self.radius) and self.radius >= 0):
            raise ValueError("the tube radius must be finite and >= 0")
        if not (0 <= self.goal_radius <= self.radius or self.radius == 0):
            raise ValueError("the goal radius must be in [0, radius]")
        if not (0 < self.slope <= 1):
            raise ValueError("the taper slope must be in (0, 1]")
        if self.room is not None and not (math.isfinite(self.room) and self.room >= 0):
            raise ValueError("the goal's room must be finite and >= 0")
        if not (math.isfinite(self.start_exempt) and self.start_exempt >= 0):
            raise ValueError("the start's exempt distance must be finite and >= 0")

    def along(
        self, waypoints: np.ndarray, radius: np.ndarray | None = None, ends: tuple[np.ndarray, np.ndarray] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The path with taper waypoints added near its ends, and the radius at every waypoint
        (`radius`: one per given waypoint, at most self.radius; default self.radius).
        `ends`: the (start, goal) of the whole move when `waypoints` is only a piece of it,
        so that the piece is laid out (and certified) as it will be in the whole."""
        wp = np.asarray(waypoints, dtype=float).reshape(-1, 3)
        full = np.full(len(wp), self.radius) if radius is None else np.minimum(np.asarray(radius, float), self.radius)
        if self.radius == 0:
            return wp, np.zeros(len(wp))
        if ends is None and (len(wp) < 2 or not np.any(wp != wp[0])):  # no motion: it settles at its goal
            return wp[:1], np.minimum(full[:1], self.goal_radius)
        start, goal = (wp[0], wp[-1]) if ends is None else (np.asarray(ends[0], float), np.asarray(ends[1], float))
        reach = self.radius / self.slope  # beyond this distance from an end, no taper
        dists = _taper_distances(reach)
        exempt = self.start_exempt
        pts, rad = [wp[0]], [full[0]]
        for k in range(len(wp) - 1):
            a, b = wp[k], wp[k + 1]
            ts = set()
            for end, offset in ((start, exempt), (goal, 0.0)):
                if segment_distance(a, b, end) < reach + offset:
                    ts.update(_crossings(a, b, end, offset + dists))
                    if offset:
                        ts.update(_crossings(a, b, end, np.array([offset])))
            for t in sorted(t for t in ts if 0 < t < 1):
                pts.append(a + t * (b - a))
                rad.append(max(full[k], full[k + 1]))
            pts.append(b)
            rad.append(full[k + 1])
        pts_a, rad_a = np.array(pts), np.array(rad)
        d_start = np.maximum(np.linalg.norm(pts_a - start, axis=1) - exempt, 0.0)
        d_goal = np.linalg.norm(pts_a - goal, axis=1)
        rad_a = np.minimum(rad_a, np.minimum(self.slope * d_start, self.goal_radius + self.slope * d_goal))
        return pts_a, rad_a


def _taper_distances(reach: float) -> np.ndarray:
    """Distances from an end where taper waypoints go: from TAPER_MIN up to reach, TAPER_RATIO apart."""
    if reach <= TAPER_MIN:
        return np.array([reach])
    n = int(math.ceil(math.log(reach / TAPER_MIN) / math.log(TAPER_RATIO)))
    return np.append(TAPER_MIN * TAPER_RATIO ** np.arange(n), reach)


def _crossings(a: np.ndarray, b: np.ndarray, p: np.ndarray, dists: np.ndarray) -> list[float]:
    """Parameters t in (0, 1) where |a + t (b - a) - p| equals one of dists."""
    d = b - a
    A = float(d @ d)
    if A == 0:
        return []
    B = 2.0 * float((a - p) @ d)
    C0 = float((a - p) @ (a - p))
    disc = B * B - 4 * A * (C0 - dists**2)
    ok = disc >= 0
    root = np.sqrt(disc[ok])
    ts = np.concatenate([(-B - root) / (2 * A), (-B + root) / (2 * A)])
    return ts[(ts > 0) & (ts < 1)].tolist()
