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


@dataclass(frozen=True)
class Candidate:
    waypoints: np.ndarray  # (4, 3) rad
    morphology: str  # cis | trans
    zeta: float
    delta: float
    length: float


def _basis(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.eye(3)[int(np.argmin(np.abs(axis)))]
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(axis, e1)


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
        self.flat = aspect.mask.reshape(-1)
        self.dims = np.array(aspect.shape)
        self.strides = np.array([aspect.shape[1] * aspect.shape[2], aspect.shape[2], 1])
        self.inv_res = 1.0 / aspect.resolution

    def inside(self, pts: np.ndarray) -> np.ndarray:
        idx = np.rint((pts - self.aspect.lower) * self.inv_res).astype(np.int64)
        ok = np.all((idx >= 0) & (idx < self.dims), axis=-1)
        lin = np.where(ok, idx @ self.strides, 0)
        return ok & self.flat[lin]

    def paths_inside(self, wps: np.ndarray) -> np.ndarray:
        """For polylines (M, K, 3): all points at <= 0.7 cell spacing inside A3, checked in
        coarse-to-fine (van der Corput) order so failures are found early."""
        m = len(wps)
        alive = self.inside(wps.reshape(-1, 3)).reshape(m, -1).all(axis=1)
        seg_a, seg_b = wps[:, :-1], wps[:, 1:]
        seg_len = np.linalg.norm(seg_b - seg_a, axis=-1)  # (M, K-1)
        max_len = float(seg_len.max()) if seg_len.size else 0.0
        n_fine = max(1, int(math.ceil(max_len / (CHECK_SPACING_CELLS * self.aspect.resolution))))
        levels = max(1, int(math.ceil(math.log2(n_fine))))
        done = np.zeros(1)
        for level in range(1, levels + 1):
            idx = np.flatnonzero(alive)
            if not len(idx):
                break
            denom = 2**level
            t = np.arange(1, denom, 2) / denom  # new points at this level
            t = t[~np.isin(t, done)]
            done = np.concatenate([done, t])
            pts = seg_a[idx, :, None, :] + t[None, None, :, None] * (seg_b[idx] - seg_a[idx])[:, :, None, :]
            ok = self.inside(pts.reshape(-1, 3)).reshape(len(idx), -1).all(axis=1)
            alive[idx[~ok]] = False
        return alive


def _sorted_candidates(q0: np.ndarray, qf: np.ndarray):
    """Every (zeta, delta, cis/trans) candidate, shortest first: (zeta, delta, trans, lengths, waypoints)."""
    length = float(np.linalg.norm(qf - q0))
    zeta = np.arange(ZETA_STEPS) * (2 * math.pi / ZETA_STEPS)
    zz, dd, tt = np.meshgrid(zeta, np.radians(DELTA_DEG), np.array([False, True]), indexing="ij")
    zz, dd, tt = zz.ravel(), dd.ravel(), tt.ravel()
    lengths = candidate_lengths(length, dd, tt)
    order = np.argsort(lengths, kind="stable")
    zz, dd, tt, lengths = zz[order], dd[order], tt[order], lengths[order]
    return zz, dd, tt, lengths, candidate_waypoints(q0, qf, zz, dd, tt)


def search(screen: GridScreen, q0: np.ndarray, qf: np.ndarray) -> Candidate | None:
    """The shortest feasible cis/trans path on the grid, or None."""
    length = float(np.linalg.norm(qf - q0))
    if length < 1e-9:
        return None
    zz, dd, tt, _, wps = _sorted_candidates(q0, qf)
    alive = screen.paths_inside(wps)
    if not alive.any():
        return None
    best = int(np.flatnonzero(alive)[0])
    # Refine: bisection on delta for the winner's zeta and morphology (shorter is feasible?).
    lo = max(0.0, dd[best] - math.radians(DELTA_DEG[1] - DELTA_DEG[0]))
    hi = dd[best]
    z, tr = zz[best], tt[best]
    zeta_ref = np.array([z])
    for _ in range(5):
        mid = (lo + hi) / 2
        wp = candidate_waypoints(q0, qf, zeta_ref, np.array([mid]), np.array([tr]))
        if screen.paths_inside(wp)[0]:
            hi = mid
        else:
            lo = mid
    wp = candidate_waypoints(q0, qf, zeta_ref, np.array([hi]), np.array([tr]))[0]
    return Candidate(
        wp, "trans" if tr else "cis", float(z), float(hi), float(candidate_lengths(length, np.array([hi]), np.array([tr]))[0])
    )


def ranked_candidates(screen: GridScreen, q0: np.ndarray, qf: np.ndarray, limit: int = 8) -> list[Candidate]:
    """Several grid-feasible candidates, shortest first (used when the best fails certification)."""
    zz, dd, tt, lengths, wps = _sorted_candidates(q0, qf)
    alive = np.flatnonzero(screen.paths_inside(wps))[:limit]
    return [Candidate(wps[k], "trans" if tt[k] else "cis", float(zz[k]), float(dd[k]), float(lengths[k])) for k in alive]
