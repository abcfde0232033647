"""Certification: every returned path is re-checked densely with the exact checker.

The bound used (why the spacing is enough):
  A joint step dq moves a point at radius r of a proximal link by at most r*|dq|_inf and a
  point of a platform-attached solid by at most r*sigma_max(J)*|dq|_2; a point inside an
  arc link moves at most twice its end points' motion. So with K = 2*max(1, 1.25*s_J), where
  s_J is the largest sigma_max(J) seen on the segment, every point of every moving solid at
  radius <= r_max moves at most r_max*K*|dq|_2. Two solids approach each other by at most
  twice that. Samples spaced h apart leave every state within h/2 of a sample, so with
      h <= margin / (r_max * K)
  and clearance >= margin at every sample, the clearance of the continuous motion stays
  > 0: the swept motion is collision-free. eta and W_app are checked at the same samples,
  and the platform rotation is followed by continuation (Newton from the previous sample),
  so the assembly branch cannot jump between samples unnoticed.
Samples are checked in numpy (the same solids as FCL, held equal by the tests); the
waypoints and the closest sample are re-checked with FCL itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planner.aspect import Aspect
from planner.rotations import rotation_angle
from planner.validity import COLLISION, ValidityChecker, reason_names

SIGMA_SAFETY = 1.25


@dataclass(frozen=True)
class Certificate:
    """What was checked and what was found, for the plan reply."""

    ok: bool
    samples: int
    spacing_deg: float  # largest joint-space (L2) spacing between consecutive samples
    min_eta: float
    min_clearance_mm: float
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
            "fcl_min_clearance_mm": round(self.fcl_min_clearance_mm, 4),
            "max_sigma_j": round(self.max_sigma_j, 4),
            "bound": "h <= margin / (r_max * 2 * max(1, 1.25 * sigma_max(J)))",
            "failure": self.failure,
            "failure_at_deg": self.failure_at_deg,
        }


class Certifier:
    """Dense exact re-check of piecewise-linear joint paths."""

    def __init__(self, checker: ValidityChecker, aspect: Aspect) -> None:
        self.checker = checker
        self.aspect = aspect
        cm = checker.collision
        moving = [s for s in cm.solids if s.body != "base"]
        self.r_max = max(s.r_max for s in moving)
        self.margin = checker.geometry.margin_mm

    def _fail(self, n: int, spacing: float, why: str, q: np.ndarray | None) -> Certificate:
        at = None if q is None else np.round(np.degrees(q), 4).tolist()
        return Certificate(False, n, spacing, math.nan, math.nan, math.nan, math.nan, why, at)

    def _assemble(self, wp: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray, Certificate | None]:
        """Samples at spacing h with their platform rotations (Newton from A3 seeds)."""
        samples = _sample_path(wp, h)
        r_seed, found = self.aspect.seeds(samples)
        if not found.all():
            k = int(np.flatnonzero(~found)[0])
            return samples, r_seed, self._fail(len(samples), math.degrees(h), "outside_aspect_grid", samples[k])
        r, ok = self.checker.kin.fk_newton(samples, r_seed, iters=8)
        if not ok.all():
            k = int(np.flatnonzero(~ok)[0])
            return samples, r, self._fail(len(samples), math.degrees(h), "no_assembly", samples[k])
        return samples, r, None

    def certify(self, waypoints: np.ndarray) -> Certificate:
        wp = np.atleast_2d(np.asarray(waypoints, dtype=float))
        kin = self.checker.kin
        if len(wp) < 2:
            wp = np.vstack([wp, wp])
        # First pass at a coarse spacing (1 deg) to learn sigma_max(J) along the path; the fine
        # pass re-measures it and resamples if it grew.
        h0 = math.radians(1.0)
        samples, r, fail = self._assemble(wp, h0)
        if fail is not None:
            return fail
        sigma = float(np.nanmax(np.linalg.svd(kin.jacobian(samples, r), compute_uv=False)[:, 0]))
        if not math.isfinite(sigma):
            return self._fail(len(samples), math.degrees(h0), "singular", None)
        k_factor = 2.0 * max(1.0, SIGMA_SAFETY * sigma)
        h = self.margin / (self.r_max * k_factor)
        if h < h0:
            samples, r, fail = self._assemble(wp, h)
            if fail is not None:
                return fail
        # Branch continuity: consecutive platform rotations may differ only by what J allows.
        step_rot = rotation_angle(np.einsum("nij,nkj->nik", r[1:], r[:-1]))
        dq = np.linalg.norm(np.diff(samples, axis=0), axis=1)
        sig_all = np.linalg.svd(kin.jacobian(samples, r), compute_uv=False)[:, 0]
        sigma = max(sigma, float(np.nanmax(sig_all)))
        if np.any(step_rot > 2.0 * SIGMA_SAFETY * sigma * dq + 1e-9):
            k = int(np.argmax(step_rot - 2.0 * SIGMA_SAFETY * sigma * dq))
            return self._fail(len(samples), math.degrees(h), "assembly_branch_jump", samples[k])
        if SIGMA_SAFETY * sigma * 2.0 > k_factor + 1e-12:
            # sigma grew on the fine pass beyond the bound used: resample once more, finer.
            samples, r, fail = self._assemble(wp, self.margin / (self.r_max * 2.0 * SIGMA_SAFETY * sigma * 1.05))
            if fail is not None:
                return fail
        ev = self.checker.evaluate(samples, r)
        spacing = float(np.max(np.linalg.norm(np.diff(samples, axis=0), axis=1))) if len(samples) > 1 else 0.0
        if not ev.valid.all():
            k = int(np.flatnonzero(~ev.valid)[0])
            return self._fail(len(samples), math.degrees(spacing), ",".join(reason_names(int(ev.reasons[k]))), samples[k])
        # FCL itself at the waypoints and at the closest sample.
        wp_r, wp_ok = kin.fk_newton(wp, self.aspect.seeds(wp)[0], iters=8)
        k_min = int(np.argmin(ev.clearance_mm))
        fcl_min = self.checker.collision.fcl_clearance(samples[k_min], r[k_min])[0]
        for qk, rk in zip(wp, wp_r):
            fcl_min = min(fcl_min, self.checker.collision.fcl_clearance(qk, rk)[0])
        if fcl_min < self.margin or not wp_ok.all():
            return self._fail(len(samples), math.degrees(spacing), reason_names(COLLISION)[0] + "_fcl", None)
        return Certificate(
            True,
            len(samples),
            math.degrees(spacing),
            float(ev.eta.min()),
            float(np.nanmin(ev.clearance_mm)),
            fcl_min,
            sigma,
        )


def _sample_path(wp: np.ndarray, h: float) -> np.ndarray:
    """Points along the polyline with L2 spacing <= h, waypoints included."""
    out = [wp[:1]]
    for a, b in zip(wp[:-1], wp[1:]):
        n = max(1, int(math.ceil(float(np.linalg.norm(b - a)) / h)))
        t = np.arange(1, n + 1)[:, None] / n
        out.append(a + t * (b - a))
    return np.vstack(out)
