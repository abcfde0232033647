"""The paper's planner (2.3.2, eq. 5-7c): direct segment, else k = 2 via points, cis or trans.

Q1, Q2 lie on the planes at 1/3 and 2/3 of Q0f (C3), in one plane of the bundle around the
axis Q0f at angle zeta (C4), with equal deviation delta (C5). For a given |delta| the path
length does not depend on zeta, and cis is shorter than trans, so every candidate's length
is known before it is checked. All candidates are screened together against the aspect
grid, coarse points first (midpoints, then quarter points, ...), so most infeasible ones
are dropped after a handful of lookups; the shortest survivor wins and is refined by
bisection on delta. Only the winner goes to the exact certifier.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planner.aspect import Aspect

ZETA_STEPS = 24  # zeta in [0, 2 pi): with delta > 0 this covers delta in (-pi/2, pi/2), zeta in [0, pi)
DELTA_DEG = np.arange(2.0, 80.1, 2.0)
CHECK_SPACING_CELLS = 0.7
REFINE_STEPS = 8  # delta refinement: 2 deg / 8 = 0.25 deg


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

    def inside(self, pts: np.ndarray) -> np.ndarray:
        idx = np.rint((pts - self.origin) * self.inv_res).astype(np.int64)
        np.clip(idx, 0, self.hi, out=idx)
        return self.flat[idx @ self.strides]

    def _levels(self, seg_len_max: float) -> int:
        n_fine = max(1, int(math.ceil(seg_len_max / (CHECK_SPACING_CELLS * self.aspect.resolution))))
        return max(1, int(math.ceil(math.log2(n_fine))))

    def _screen(self, wps: np.ndarray, alive: np.ndarray, level_from: int, level_to: int) -> None:
        """Drop (in place) candidates with a point outside A3 at bisection levels [from, to]."""
        seg_a, seg_b = wps[:, :-1], wps[:, 1:]
        for level in range(level_from, level_to + 1):
            idx = np.flatnonzero(alive)
            if not len(idx):
                return
            denom = 2**level
            t = np.arange(1, denom, 2) / denom  # the points new at this level
            a = seg_a[idx]
            pts = a[:, :, None, :] + t[None, None, :, None] * (seg_b[idx] - a)[:, :, None, :]
            ok = self.inside(pts.reshape(-1, 3)).reshape(len(idx), -1).all(axis=1)
            alive[idx[~ok]] = False

    def paths_inside(self, wps: np.ndarray) -> np.ndarray:
        """For polylines (M, K, 3): all points at <= 0.7 cell spacing inside A3, checked in
        coarse-to-fine (bisection) order so failures are found early."""
        m = len(wps)
        alive = self.inside(wps.reshape(-1, 3)).reshape(m, -1).all(axis=1)
        seg_len = np.linalg.norm(np.diff(wps, axis=1), axis=-1)
        self._screen(wps, alive, 1, self._levels(float(seg_len.max()) if seg_len.size else 0.0))
        return alive

    def first_inside(self, wps: np.ndarray, coarse_levels: int = 3, chunk: int = 256, batch: int = 8) -> int | None:
        """Index of the first polyline (they come shortest first) that is fully inside A3.

        Candidates are taken in chunks in their (length) order: each chunk gets the cheap
        coarse levels, then its survivors get the fine levels a small batch at a time. The
        first winner is the shortest feasible one, so later chunks are never looked at."""
        for c0 in range(0, len(wps), chunk):
            part = wps[c0 : c0 + chunk]
            alive = self.inside(part.reshape(-1, 3)).reshape(len(part), -1).all(axis=1)
            self._screen(part, alive, 1, coarse_levels)
            survivors = np.flatnonzero(alive)
            for b0 in range(0, len(survivors), batch):
                sel = survivors[b0 : b0 + batch]
                sub = part[sel]
                ok = np.ones(len(sel), dtype=bool)
                seg_len = np.linalg.norm(np.diff(sub, axis=1), axis=-1)
                self._screen(sub, ok, coarse_levels + 1, self._levels(float(seg_len.max())))
                if ok.any():
                    return c0 + int(sel[np.flatnonzero(ok)[0]])
        return None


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


def search(screen: GridScreen, q0: np.ndarray, qf: np.ndarray, metric: str = "length") -> Candidate | None:
    """The cheapest feasible cis/trans path on the grid, or None."""
    if float(np.linalg.norm(qf - q0)) < 1e-9:
        return None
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
