"""Certification: every returned path is re-checked densely with the exact checker.

The bound used (why the samples are enough):
  A joint step dq moves a point at radius r of a proximal link by at most r*|dq|_inf and a
  point of a platform-attached solid by at most r*sigma_max(J)*|dq|_2; a point inside an
  arc link moves at most twice its end points' motion. So every point of every moving solid
  at radius <= r_max moves at most r_max*K*|dq|_2, K = 2*max(1, 1.25*s_J), with s_J the
  larger sigma_max(J) of the interval's two ends (intervals are at most 1 deg, so J changes
  little inside one; the 1.25 covers that). Two solids approach each other by at most
      rate = 2 * r_max * K  (mm per rad).
  Between samples k and k+1, a distance h apart, with exact clearances c_k and c_k+1, the
  clearance of the continuous motion is at least (c_k + c_k+1 - rate*h) / 2. Intervals are
  bisected until rate*h <= c_k + c_k+1 - margin, so the whole motion keeps at least
  margin/2 of clearance while every sample keeps the full margin. eta and W_app are checked
  at every sample; where eta is below 1.5*eta_thr the samples are at most 0.1 deg apart.
  The platform rotation of each new sample is found by Newton from its neighbour and the
  rotation step must stay within what J allows, so the assembly branch cannot jump.
Samples are checked by the compiled kernel (the same computation as the numpy checker and
the same solids as FCL, all held equal by the tests); the
closest sample and the closest others near contact are re-checked with FCL itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planner.aspect import NEIGHBOUR_OFFSETS, Aspect
from planner.kernels import Kernels, grid_seeds
from planner.rotations import rotation_angle
from planner.validity import COLLISION, ValidityChecker, reason_names

SIGMA_SAFETY = 1.25
MAX_STEP = math.radians(1.0)
ETA_FINE_STEP = math.radians(0.1)
ETA_NEAR_FACTOR = 1.5
MIN_STEP = 1e-5  # rad: an interval that still needs splitting below this is not certifiable
MAX_ROUNDS = 24
# Numpy clearances above this are lower bounds (conservative). At the 1 deg maximum step the
# bound needs c_k + c_k+1 >= rate*h + margin, about 15 mm for sigma_max(J) ~ 1, so a bound of
# 15 mm per sample rarely forces a split; below it distances are exact.
CLEARANCE_CUTOFF_MM = 15.0
FCL_WINDOW_MM = 1.0  # other states and pairs within margin + this are re-checked with FCL
FCL_MAX_STATES = 3


@dataclass(frozen=True)
class Certificate:
    """What was checked and what was found, for the plan reply."""

    ok: bool
    samples: int
    spacing_deg: float  # largest joint-space (L2) spacing between consecutive samples
    min_eta: float
    min_clearance_mm: float  # at the samples
    continuous_clearance_mm: float  # lower bound over the whole continuous motion
    fcl_min_clearance_mm: float
    max_sigma_j: float
    failure: str | None = None
    failure_at_deg: list[float] | None = None

    def as_dict(self) -> dict:
        return {
            "ok": self.ok,
            "samples": self.samples,
            "spacing_deg": round(self.spacing_deg, 6),
            "min_eta": round(self.min_eta, 6),
            "min_clearance_mm": round(self.min_clearance_mm, 4),
            "continuous_clearance_mm": round(self.continuous_clearance_mm, 4),
            "fcl_min_clearance_mm": round(self.fcl_min_clearance_mm, 4),
            "max_sigma_j": round(self.max_sigma_j, 4),
            "bound": "(c_k + c_k+1 - 2 r_max K h) / 2 >= margin / 2, K = 2 max(1, 1.25 sigma_max(J))",
            "failure": self.failure,
            "failure_at_deg": self.failure_at_deg,
        }


class Certifier:
    """Dense exact re-check of piecewise-linear joint paths, refined where the bound needs it."""

    def __init__(self, checker: ValidityChecker, aspect: Aspect) -> None:
        self.checker = checker
        self.aspect = aspect
        cm = checker.collision
        moving = [s for s in cm.solids if s.body != "base"]
        self.r_max = max(s.r_max for s in moving)
        self.margin = checker.geometry.margin_mm
        self.eta_near = ETA_NEAR_FACTOR * checker.geometry.eta_threshold
        self.kernels = Kernels(checker)
        a = aspect
        self._seed_args = (
            np.ascontiguousarray(a.lower),
            1.0 / a.resolution,
            np.array(a.shape, dtype=np.int64),
            a.cells,
            np.ascontiguousarray(a.quats),
            NEIGHBOUR_OFFSETS.astype(np.int64),
        )

    def _seeds(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return grid_seeds(np.ascontiguousarray(q), *self._seed_args)

    def _fail(self, n: int, why: str, q: np.ndarray | None) -> Certificate:
        at = None if q is None else np.round(np.degrees(q), 4).tolist()
        nan = math.nan
        return Certificate(False, n, nan, nan, nan, nan, nan, nan, why, at)

    def certify(self, waypoints: np.ndarray) -> Certificate:
        wp = np.atleast_2d(np.asarray(waypoints, dtype=float))
        if len(wp) < 2:
            wp = np.vstack([wp, wp])
        q, t, is_wp = _sample_path(wp, MAX_STEP)
        r_seed, found = self._seeds(q)
        if not found.all():
            k = int(np.flatnonzero(~found)[0])
            return self._fail(len(q), "outside_aspect_grid", q[k])
        r, reasons, eta, sigma, clear, pairs = self.kernels.evaluate(q, r_seed, CLEARANCE_CUTOFF_MM)
        for _ in range(MAX_ROUNDS):
            if np.any(reasons):
                k = int(np.flatnonzero(reasons)[0])
                return self._fail(len(q), ",".join(reason_names(int(reasons[k]))), q[k])
            h = np.linalg.norm(np.diff(q, axis=0), axis=1)
            s_j = SIGMA_SAFETY * np.maximum(sigma[1:], sigma[:-1])
            rate = 2.0 * self.r_max * 2.0 * np.maximum(1.0, s_j)
            slack = clear[1:] + clear[:-1] - rate * h
            rot = rotation_angle(np.einsum("nij,nkj->nik", r[1:], r[:-1]))
            split = (slack < self.margin) | (rot > s_j * h + 1e-9)
            split |= (np.minimum(eta[1:], eta[:-1]) < self.eta_near) & (h > ETA_FINE_STEP)
            if not split.any():
                break
            idx = np.flatnonzero(split)
            if np.any(h[idx] < MIN_STEP):
                k = int(idx[np.argmin(h[idx])])
                why = "assembly_branch_jump" if rot[k] > s_j[k] * h[k] + 1e-9 else "clearance_not_certifiable"
                return self._fail(len(q), why, q[k])
            qm = (q[idx] + q[idx + 1]) / 2
            # Seeded by the left neighbour's exact rotation: continuation along the path.
            rm, rsm, etam, sigm, clm, pcm = self.kernels.evaluate(qm, r[idx], CLEARANCE_CUTOFF_MM)
            # Insert the midpoints after their left neighbours.
            pos = idx + 1
            q = np.insert(q, pos, qm, axis=0)
            r = np.insert(r, pos, rm, axis=0)
            t = np.insert(t, pos, (t[idx] + t[idx + 1]) / 2)
            is_wp = np.insert(is_wp, pos, False)
            reasons = np.insert(reasons, pos, rsm)
            eta = np.insert(eta, pos, etam)
            clear = np.insert(clear, pos, clm)
            sigma = np.insert(sigma, pos, sigm)
            pairs = np.insert(pairs, pos, pcm, axis=0)
        else:
            return self._fail(len(q), "refinement_budget_exhausted", None)
        h = np.linalg.norm(np.diff(q, axis=0), axis=1)
        rate = 2.0 * self.r_max * 2.0 * np.maximum(1.0, SIGMA_SAFETY * np.maximum(sigma[1:], sigma[:-1]))
        continuous = float(np.min((clear[1:] + clear[:-1] - rate * h) / 2)) if len(h) else float(clear.min())
        # FCL itself wherever contact is within reach: every sample (waypoints included) that
        # the numpy model puts within margin + FCL_WINDOW_MM, on each pair that close, and
        # always the closest sample. Elsewhere the numpy model, equal to FCL by the tests,
        # stands: FCL there could only confirm a large clearance.
        close = np.flatnonzero(clear < self.margin + FCL_WINDOW_MM)
        check = np.unique(np.concatenate([close, [int(np.argmin(clear))]]))
        if len(check) > FCL_MAX_STATES:  # keep the closest ones
            check = check[np.argsort(clear[check])[:FCL_MAX_STATES]]
        fcl_min = math.inf
        for k in check:
            near = np.flatnonzero(pairs[k] < self.margin + FCL_WINDOW_MM)
            sel = np.union1d(near, [int(np.argmin(pairs[k]))])
            fcl_min = min(fcl_min, float(self.checker.collision.fcl_pairs(q[k], r[k], sel).min()))
        if fcl_min < self.margin:
            return self._fail(len(q), reason_names(COLLISION)[0] + "_fcl", None)
        return Certificate(
            True,
            len(q),
            math.degrees(float(h.max())) if len(h) else 0.0,
            float(eta.min()),
            float(clear.min()),
            continuous,
            fcl_min,
            float(sigma.max()),
        )


def _sample_path(wp: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points along the polyline with L2 spacing <= h: (points, path parameter, is_waypoint)."""
    pts, ts, flags = [wp[:1]], [np.zeros(1)], [np.array([True])]
    t0 = 0.0
    for a, b in zip(wp[:-1], wp[1:]):
        seg = float(np.linalg.norm(b - a))
        n = max(1, int(math.ceil(seg / h)))
        u = np.arange(1, n + 1) / n
        pts.append(a + u[:, None] * (b - a))
        ts.append(t0 + u * seg)
        f = np.zeros(n, dtype=bool)
        f[-1] = True
        flags.append(f)
        t0 += seg
    return np.vstack(pts), np.concatenate(ts), np.concatenate(flags)
