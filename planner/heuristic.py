"""The paper's planner (2.3.2, eq. 5-7c): direct segment, else k = 2 via points, cis or trans.

Q1, Q2 lie on the planes at 1/3 and 2/3 of Q0f (C3), in one plane of the bundle around the
axis Q0f at angle zeta (C4), with equal deviation delta (C5). For a given |delta| the path
length does not depend on zeta, and cis is shorter than trans, so every candidate's length
is known before it is checked. All candidates are screened in that order against the
aspect grid by a compiled loop that drops a candidate at its first point outside A3
(every 8th point first), so infeasible ones cost a handful of lookups; the first survivor
is the shortest, and wins and is refined by
bisection on delta. Only the winner goes to the exact certifier.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planner import kernels
from planner.aspect import Aspect

ZETA_STEPS = 24  # zeta in [0, 2 pi): with delta > 0 this covers delta in (-pi/2, pi/2), zeta in [0, pi)
DELTA_DEG = np.arange(2.0, 80.1, 2.0)
CHECK_SPACING_CELLS = 0.7
REFINE_STEPS = 8  # delta refinement: 2 deg / 8 = 0.25 deg
COARSE_STRIDE = 8


@dataclass(frozen=True)
class Candidate:
    waypoints: np.ndarray  # (4, 3) rad
    morphology: str  # cis | trans
    zeta: float
    delta: float
    length: float


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _basis(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors completing `axis` to an orthonormal frame (the bundle's plane normals)."""
    helper = np.eye(3)[int(np.argmin(np.abs(axis)))]
    e1 = _cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    return e1, _cross(axis, e1)


def candidate_waypoints(q0: np.ndarray, qf: np.ndarray, zeta: np.ndarray, delta: np.ndarray, trans: np.ndarray) -> np.ndarray:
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


class GridScreen:
    """Vectorised segment checks against the aspect grid (the fast, approximate check)."""

    def __init__(self, aspect: Aspect) -> None:
        self.aspect = aspect
        # One empty cell of padding on every face: out-of-grid points are clamped onto the
        # padding (never in A3) instead of being bounds-checked, which halves a lookup's cost.
        padded = np.zeros(tuple(s + 2 for s in aspect.shape), dtype=bool)
        padded[1:-1, 1:-1, 1:-1] = aspect.mask
        self.flat = padded.reshape(-1)
        self.hi = np.array(padded.shape) - 1
        self.strides = np.array([padded.shape[1] * padded.shape[2], padded.shape[2], 1])
        self.inv_res = 1.0 / aspect.resolution
        self.origin = aspect.lower - aspect.resolution  # centre of padded cell 0
        self._args = (
            self.flat,
            np.ascontiguousarray(self.origin),
            float(self.inv_res),
            self.hi.astype(np.int64),
            self.strides.astype(np.int64),
        )
        self._spacing = CHECK_SPACING_CELLS * aspect.resolution

    def inside(self, pts: np.ndarray) -> np.ndarray:
        idx = np.rint((pts - self.origin) * self.inv_res).astype(np.int64)
        np.clip(idx, 0, self.hi, out=idx)
        return self.flat[idx @ self.strides]

    def point_inside(self, x: float, y: float, z: float) -> bool:
        """One state, compiled: the sampling planner's validity callback."""
        return bool(kernels.point_inside(*self._args, x, y, z))

    def paths_inside(self, wps: np.ndarray) -> np.ndarray:
        """For polylines (M, K, 3): whether every point at <= 0.7 cell spacing is inside A3."""
        wps = np.ascontiguousarray(wps, dtype=float)
        return kernels.all_inside(*self._args, wps, self._spacing, COARSE_STRIDE)

    def first_inside(self, wps: np.ndarray) -> int | None:
        """Index of the first polyline (they come cheapest first) fully inside A3.

        Compiled: each candidate is dropped at its first point outside A3, points every
        COARSE_STRIDE-th first, so infeasible candidates cost a handful of lookups."""
        k = kernels.first_inside(*self._args, np.ascontiguousarray(wps, dtype=float), self._spacing, COARSE_STRIDE)
        return None if k < 0 else int(k)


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


def search(screen: GridScreen, q0: np.ndarray, qf: np.ndarray, metric: str = "length") -> Candidate | None:
    """The cheapest feasible cis/trans path on the grid, or None."""
    d = qf - q0
    length = float(np.linalg.norm(d))
    if length < 1e-9:
        return None
    if metric == "length":
        e1, e2 = _basis(d / length)
        k = kernels.first_template(*screen._args, q0, qf, e1, e2, LENGTH_COEF, screen._spacing, COARSE_STRIDE)
        if k < 0:
            return None
        zz, dd, tt = LENGTH_PARAMS[:, 0], LENGTH_PARAMS[:, 1], LENGTH_PARAMS[:, 2] > 0.5
        best = int(k)
    else:
        zz, dd, tt, _, wps = _sorted_candidates(q0, qf, metric)
        best = screen.first_inside(wps)
        if best is None:
            return None
    # Refine delta between the previous (infeasible) step and the winner, for the winner's
    # zeta and morphology, in one batch; keep the cheapest feasible of the refined set.
    z, tr, hi = zz[best], tt[best], dd[best]
    step = math.radians(DELTA_DEG[1] - DELTA_DEG[0])
    fine = np.linspace(max(1e-4, hi - step), hi, REFINE_STEPS + 1)
    wps_fine = candidate_waypoints(q0, qf, np.full(len(fine), z), fine, np.full(len(fine), tr))
    ok = np.flatnonzero(screen.paths_inside(wps_fine[:-1]))
    ok = np.append(ok, len(fine) - 1)  # the winner itself passed already
    cost = candidate_metric(wps_fine[ok], metric)
    k = int(ok[np.argmin(cost)])
    return Candidate(
        wps_fine[k],
        "trans" if tr else "cis",
        float(z),
        float(fine[k]),
        float(np.linalg.norm(np.diff(wps_fine[k], axis=0), axis=1).sum()),
    )


def ranked_candidates(
    screen: GridScreen, q0: np.ndarray, qf: np.ndarray, limit: int = 8, metric: str = "length"
) -> list[Candidate]:
    """Several grid-feasible candidates, cheapest first (used when the best fails certification)."""
    zz, dd, tt, _, wps = _sorted_candidates(q0, qf, metric)
    alive = np.flatnonzero(screen.paths_inside(wps))[:limit]
    lengths = np.linalg.norm(np.diff(wps[alive], axis=1), axis=-1).sum(axis=-1)
    return [
        Candidate(wps[k], "trans" if tt[k] else "cis", float(zz[k]), float(dd[k]), float(lk)) for k, lk in zip(alive, lengths)
    ]
