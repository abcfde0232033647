"""The paper's heuristic (2.3.2, eq. 5-7c): k = 2 via points, cis or trans.

Q1, Q2 lie on the planes at 1/3 and 2/3 of Q0f (C3), in one plane of the bundle around the
axis Q0f at angle zeta (C4), with equal deviation delta (C5). For a given |delta| the path
length does not depend on zeta, and cis is shorter than trans, so every candidate's length
is known before it is checked. All candidates are screened in that order against the
aspect grid by a compiled loop that drops a candidate at its first point outside A3
(every 8th point first), so infeasible ones cost a handful of lookups; the first survivor
is the shortest, wins and is refined by bisection on
delta. Only the winner goes to the exact certifier.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from planner.planners.base import Path, PathPlanner, SearchQuery
from planner.screen import GridScreen

ZETA_STEPS = 24  # zeta in [0, 2 pi): with delta > 0 this covers delta in (-pi/2, pi/2), zeta in [0, pi)
DELTA_DEG = np.arange(2.0, 80.1, 2.0)
REFINE_STEPS = 8  # delta refinement: 2 deg / 8 = 0.25 deg
ALTERNATIVES = 8  # candidates tried after the winner fails certification


@dataclass(frozen=True)
class Candidate:
    waypoints: np.ndarray  # (4, 3) rad
    morphology: str  # cis | trans
    zeta: float
    delta: float
    length: float


def _basis(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors completing `axis` to an orthonormal frame (the bundle's plane normals).
    In plain floats: numpy's per-call overhead on 3-vectors dominates at this size."""
    a0, a1, a2 = axis.tolist()
    m = (abs(a0), abs(a1), abs(a2))
    k = m.index(min(m))  # the helper axis: the unit vector least aligned with `axis`
    h = [0.0, 0.0, 0.0]
    h[k] = 1.0
    x, y, z = a1 * h[2] - a2 * h[1], a2 * h[0] - a0 * h[2], a0 * h[1] - a1 * h[0]
    n = math.sqrt(x * x + y * y + z * z)
    x, y, z = x / n, y / n, z / n
    return np.array((x, y, z)), np.array((a1 * z - a2 * y, a2 * x - a0 * z, a0 * y - a1 * x))


def candidate_waypoints(
    q0: np.ndarray, qf: np.ndarray, zeta: np.ndarray, delta: np.ndarray, trans: np.ndarray
) -> np.ndarray:
    """Waypoints (M, 4, 3) for arrays of (zeta, delta, trans) (eq. 7c's parametrisation)."""
    d = qf - q0
    length = float(np.linalg.norm(d))
    a = d / length
    e1, e2 = _basis(a)
    n = np.cos(zeta)[:, None] * e1 + np.sin(zeta)[:, None] * e2
    h = (length / 3) * np.tan(delta)[:, None] * n
    q1 = q0 + d / 3 + h
    q2 = q0 + 2 * d / 3 + np.where(trans[:, None], -h, h)
    m = len(zeta)
    return np.stack([np.broadcast_to(q0, (m, 3)), q1, q2, np.broadcast_to(qf, (m, 3))], axis=1)


def candidate_lengths(length: float, delta: np.ndarray, trans: np.ndarray) -> np.ndarray:
    third = length / 3
    side = 2 * third / np.cos(delta)
    middle = np.where(trans, np.sqrt(third**2 + (2 * third * np.tan(delta)) ** 2), third)
    return side + middle


def candidate_metric(wps: np.ndarray, metric: str) -> np.ndarray:
    """Path cost per candidate: L2 length (eq. 7c) or the sum of per-segment L-inf joint
    travel, which governs motion time when every joint runs at the same speed limit."""
    d = np.diff(wps, axis=1)
    if metric == "time":
        return np.abs(d).max(axis=-1).sum(axis=-1)
    return np.linalg.norm(d, axis=-1).sum(axis=-1)


def _sorted_candidates(q0: np.ndarray, qf: np.ndarray, metric: str = "length"):
    """Every (zeta, delta, cis/trans) candidate, cheapest first: (zeta, delta, trans, cost, waypoints)."""
    zeta = np.arange(ZETA_STEPS) * (2 * math.pi / ZETA_STEPS)
    zz, dd, tt = np.meshgrid(zeta, np.radians(DELTA_DEG), np.array([False, True]), indexing="ij")
    zz, dd, tt = zz.ravel(), dd.ravel(), tt.ravel()
    wps = candidate_waypoints(q0, qf, zz, dd, tt)
    cost = candidate_metric(wps, metric)
    order = np.argsort(cost, kind="stable")
    return zz[order], dd[order], tt[order], cost[order], wps[order]


def _length_template() -> tuple[np.ndarray, np.ndarray]:
    """The length-metric candidate order, which does not depend on the query: path length is
    L * f(delta, morphology). Rows (c1, c2, trans) with h = L * (c1 e1 + c2 e2); and the
    matching (zeta, delta) rows."""
    zeta = np.arange(ZETA_STEPS) * (2 * math.pi / ZETA_STEPS)
    zz, dd, tt = np.meshgrid(zeta, np.radians(DELTA_DEG), np.array([False, True]), indexing="ij")
    zz, dd, tt = zz.ravel(), dd.ravel(), tt.ravel()
    order = np.argsort(candidate_lengths(1.0, dd, tt), kind="stable")
    zz, dd, tt = zz[order], dd[order], tt[order]
    coef = np.stack([np.cos(zz) * np.tan(dd) / 3, np.sin(zz) * np.tan(dd) / 3, tt.astype(float)], axis=1)
    return np.ascontiguousarray(coef), np.stack([zz, dd, tt.astype(float)], axis=1)


LENGTH_COEF, LENGTH_PARAMS = _length_template()


@dataclass(frozen=True)
class _LengthSearch:
    """The length-metric search's winner and what its alternatives are found from."""

    best: Candidate
    row: int  # the winner's template row (before refinement)
    e1: np.ndarray
    e2: np.ndarray
    length: float  # |qf - q0|


def _length_search(screen: GridScreen, q0: np.ndarray, qf: np.ndarray) -> _LengthSearch | None:
    """The whole length-metric search, compiled: the template's first feasible row, refined."""
    length = math.dist(q0.tolist(), qf.tolist())
    if length < 1e-9:
        return None
    e1, e2 = _basis((qf - q0) / length)
    step = math.radians(DELTA_DEG[1] - DELTA_DEG[0])
    found = screen.template_search(q0, qf, e1, e2, LENGTH_COEF, LENGTH_PARAMS, step, REFINE_STEPS)
    if found is None:
        return None
    k, delta, path_length, wp = found
    best = Candidate(wp, _morphology(k), float(LENGTH_PARAMS[k, 0]), delta, path_length)
    return _LengthSearch(best, k, e1, e2, length)


def _morphology(row: int) -> str:
    return "trans" if LENGTH_PARAMS[row, 2] > 0.5 else "cis"


def search(screen: GridScreen, q0: np.ndarray, qf: np.ndarray, metric: str = "length") -> Candidate | None:
    """The cheapest feasible cis/trans path on the grid, or None."""
    if metric == "length":
        found = _length_search(screen, q0, qf)
        return None if found is None else found.best
    length = math.dist(q0.tolist(), qf.tolist())
    if length < 1e-9:
        return None
    step = math.radians(DELTA_DEG[1] - DELTA_DEG[0])
    zz, dd, tt, _, wps = _sorted_candidates(q0, qf, metric)
    best = screen.first_inside(wps)
    if best is None:
        return None
    # Refine delta between the previous (infeasible) step and the winner, for the winner's
    # zeta and morphology, in one batch; keep the cheapest feasible of the refined set.
    z, tr, hi = zz[best], tt[best], dd[best]
    fine = np.linspace(max(1e-4, hi - step), hi, REFINE_STEPS + 1)
    wps_fine = candidate_waypoints(q0, qf, np.full(len(fine), z), fine, np.full(len(fine), tr))
    ok = np.flatnonzero(screen.paths_inside(wps_fine[:-1]))
    ok = np.append(ok, len(fine) - 1)  # the winner itself passed already
    cost = candidate_metric(wps_fine[ok], metric)
    k = int(ok[np.argmin(cost)])
    return Candidate(wps_fine[k], "trans" if tr else "cis", float(z), float(fine[k]), _length(wps_fine[k]))


def _length(wp: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(wp, axis=0), axis=1).sum())


def _template_waypoints(
    q0: np.ndarray, qf: np.ndarray, e1: np.ndarray, e2: np.ndarray, coef: np.ndarray, length: float
) -> np.ndarray:
    """Waypoints (M, 4, 3) of template rows, in the compiled screen's own arithmetic (so the
    points the screen passed are these points, to the last bit)."""
    d = qf - q0
    h = length * (coef[:, 0:1] * e1 + coef[:, 1:2] * e2)
    sign = np.where(coef[:, 2:3] > 0.5, -1.0, 1.0)
    m = len(coef)
    return np.stack(
        [np.broadcast_to(q0, (m, 3)), q0 + d / 3.0 + h, q0 + 2.0 * d / 3.0 + sign * h, np.broadcast_to(qf, (m, 3))],
        axis=1,
    )


def ranked_candidates(
    screen: GridScreen, q0: np.ndarray, qf: np.ndarray, limit: int = 8, metric: str = "length"
) -> list[Candidate]:
    """Several grid-feasible candidates, cheapest first (used when the best fails certification).
    For the length metric, the template's first feasible rows (compiled, each candidate
    dropped at its first point outside A3, instead of every candidate's whole polyline)."""
    d = qf - q0
    length = float(np.linalg.norm(d))
    if metric == "length" and length >= 1e-9:
        e1, e2 = _basis(d / length)
        rows = screen.template_feasible(q0, qf, e1, e2, LENGTH_COEF, limit)
        wps = _template_waypoints(q0, qf, e1, e2, LENGTH_COEF[rows], length)
        return [
            Candidate(w, _morphology(k), float(LENGTH_PARAMS[k, 0]), float(LENGTH_PARAMS[k, 1]), _length(w))
            for w, k in zip(wps, rows.tolist())
        ]
    zz, dd, tt, _, wps = _sorted_candidates(q0, qf, metric)
    alive = np.flatnonzero(screen.paths_inside(wps))[:limit]
    lengths = np.linalg.norm(np.diff(wps[alive], axis=1), axis=-1).sum(axis=-1)
    return [
        Candidate(wps[k], "trans" if tt[k] else "cis", float(zz[k]), float(dd[k]), float(lk))
        for k, lk in zip(alive, lengths)
    ]


class PaperHeuristic(PathPlanner):
    """The paper's cis/trans family, searched on the grid cheapest first."""

    name = "heuristic"
    failure_message = "no certified cis/trans path"

    def solve(self, query: SearchQuery, deadline: float) -> Path | None:
        best = search(self.space.screen, query.q0, query.qf, query.metric)
        return None if best is None else Path(best.waypoints, best.morphology)

    def alternatives(self, query: SearchQuery, deadline: float) -> Iterator[Path]:
        """The next cheapest grid-feasible candidates (the grid winner failed the exact check)."""
        if query.metric == "length":
            found = _length_search(self.space.screen, query.q0, query.qf)
            if found is not None:
                yield from self._rows_after(query, found, deadline)
            return
        for cand in ranked_candidates(self.space.screen, query.q0, query.qf, limit=ALTERNATIVES, metric=query.metric):
            if time.perf_counter() > deadline:
                return
            yield Path(cand.waypoints, cand.morphology)

    def proposals(self, query: SearchQuery, deadline: float) -> Iterator[Path]:
        """For the length metric, the winner and then its alternatives from the same search
        (the work `solve` and `alternatives` would each do once more)."""
        if query.metric != "length":
            yield from super().proposals(query, deadline)
            return
        found = _length_search(self.space.screen, query.q0, query.qf)
        if found is None:
            return
        yield Path(found.best.waypoints, found.best.morphology)
        yield from self._rows_after(query, found, deadline)

    def _rows_after(self, query: SearchQuery, found: _LengthSearch, deadline: float) -> Iterator[Path]:
        """ranked_candidates' ALTERNATIVES rows, found one at a time from the winner's own
        (which the search found first feasible already), each only when the one before
        failed certification: not the template scanned again from its first row for eight
        rows up front (a quarter of a millisecond, in the requests whose winner failed). The
        winner's row, unrefined, is left out where it is the refined winner itself."""
        screen, q0, qf = self.space.screen, query.q0, query.qf
        row = found.row
        for n in range(ALTERNATIVES):
            if n > 0:
                nxt = screen.template_feasible(q0, qf, found.e1, found.e2, LENGTH_COEF[row + 1 :], 1)
                if not len(nxt):
                    return
                row += 1 + int(nxt[0])
            if time.perf_counter() > deadline:
                return
            wp = _template_waypoints(q0, qf, found.e1, found.e2, LENGTH_COEF[row : row + 1], found.length)[0]
            if n == 0 and np.allclose(wp, found.best.waypoints, rtol=0.0, atol=1e-12):
                continue
            yield Path(wp, _morphology(row))

    def warm_up(self) -> None:
        q0 = self.space.home + np.radians([5.0, -5.0, 5.0])
        for metric in ("length", "time"):
            search(self.space.screen, q0, self.space.home, metric)
        ranked_candidates(self.space.screen, q0, self.space.home, limit=1)
