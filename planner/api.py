"""One-call planning API: PlanRequest in, PlanResult out, an error code for expected failures.

`auto` tries the direct segment, then the paper's cis/trans heuristic, then OMPL
RRT-Connect. Whatever planner found it, a path is returned only after the exact certifier
passed it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from planner.aspect import Aspect
from planner.certify import Certificate, Certifier
from planner.heuristic import GridScreen, ranked_candidates, search
from planner.reference import GridField, shorten_path
from planner.rrt import rrt_connect
from planner.validity import ValidityChecker, reason_names

PLANNERS = ("auto", "direct", "heuristic", "rrtconnect", "geodesic")
METRICS = ("length", "time")
AUTO_RRT_BUDGET_S = 0.2


@dataclass
class PlanRequest:
    q0: np.ndarray  # rad
    qf: np.ndarray | None = None  # rad; None = home Q_C
    planner: str = "auto"
    metric: str = "length"
    timeout: float = 1.0  # s, for the whole request
    seed: int | None = None


@dataclass
class PlanError:
    code: str
    message: str
    detail: dict = field(default_factory=dict)


@dataclass
class PlanResult:
    ok: bool
    waypoints: np.ndarray | None = None  # (K, 3) rad
    morphology: str | None = None  # direct | cis | trans | rrtconnect | geodesic
    length_l2: float = math.nan  # rad
    length_linf_sum: float = math.nan  # rad; sum of per-segment max joint travel (motion time)
    search_ms: float = math.nan
    certify_ms: float = math.nan
    wall_ms: float = math.nan  # the whole request: validation, search, certification
    certificate: Certificate | None = None
    error: PlanError | None = None
    attempts: int = 0

    @property
    def total_ms(self) -> float:
        return self.wall_ms

    def as_dict(self) -> dict:
        out: dict = {"ok": self.ok}
        if self.ok:
            out.update(
                waypoints=np.round(np.degrees(self.waypoints), 6).tolist(),
                morphology=self.morphology,
                length_deg=round(math.degrees(self.length_l2), 4),
                length_linf_sum_deg=round(math.degrees(self.length_linf_sum), 4),
                plan_ms={
                    "search": round(self.search_ms, 4),
                    "certify": round(self.certify_ms, 4),
                    "total": round(self.wall_ms, 4),
                },
                certificate=self.certificate.as_dict() if self.certificate else None,
            )
        else:
            assert self.error is not None
            out["error"] = {"code": self.error.code, "message": self.error.message, **self.error.detail}
        return out


def path_lengths(wp: np.ndarray) -> tuple[float, float]:
    d = np.diff(wp, axis=0)
    return float(np.linalg.norm(d, axis=1).sum()), float(np.abs(d).max(axis=1).sum()) if len(d) else 0.0


def _fail(code: str, message: str, **detail) -> PlanResult:
    return PlanResult(False, error=PlanError(code, message, detail))


class Planner:
    """Holds the checker, the aspect and the grid screen; plan() has no other state."""

    def __init__(self, checker: ValidityChecker, aspect: Aspect) -> None:
        self.checker = checker
        self.aspect = aspect
        self.screen = GridScreen(aspect)
        self.certifier = Certifier(checker, aspect)
        self.home = checker.geometry.q_home
        self._home_field: GridField | None = None
        self._boundary_tree = None

    def warm_up(self) -> None:
        """Pay the one-time costs now instead of on the first request that needs them: the
        grid-geodesic field to Q_C (about a second) and the loading of every compiled kernel
        (a reset, a cis/trans search and its fallbacks). Services call this at start."""
        if self._home_field is None:
            self._home_field = GridField(self.aspect, self.home)
        q0 = self.home + np.radians([5.0, -5.0, 5.0])
        search(self.screen, q0, self.home, "length")
        search(self.screen, q0, self.home, "time")
        ranked_candidates(self.screen, q0, self.home, limit=1)
        self.certifier.certify(np.vstack([q0, self.home]))
        self.screen.point_inside(*self.home)

    def _geodesic(self, q0: np.ndarray, qf: np.ndarray) -> list[np.ndarray]:
        """Grid-geodesic paths q0 -> qf: shortened first, then the raw cell path (safer)."""
        if np.allclose(qf, self.home):
            self.warm_up()
            field = self._home_field
        else:
            field = GridField(self.aspect, qf)
        cells = field.cell_path(q0)
        if cells is None:
            return []
        raw = np.vstack([q0, cells, qf])
        shortened = shorten_path(self.screen, raw)
        return [shortened, _collinear_pruned(raw)]

    # ----- input validation ----------------------------------------------------------
    def _nearest_valid(self, q: np.ndarray) -> list[float]:
        """The centre of the nearest A3 cell, in degrees (a hint for the caller). For a state
        outside A3 that is a boundary cell: a KD-tree over those, built on first use."""
        if self._boundary_tree is None:
            from scipy.spatial import cKDTree

            cells = self.aspect.boundary_cells()
            centres = self.aspect.centre(np.stack(np.unravel_index(cells, self.aspect.shape), axis=1))
            self._boundary_tree = (cKDTree(centres), centres)
        tree, centres = self._boundary_tree
        _, k = tree.query(q)
        return np.round(np.degrees(centres[int(k)]), 4).tolist()

    def _endpoint_error(self, q: np.ndarray, bits: int, which: str) -> PlanResult | None:
        """The start or goal must be an exactly valid state inside A3 (the certifier checks
        it again as part of the path; this is for a precise error before any search)."""
        code = "START_OUTSIDE_ASPECT" if which == "start" else "GOAL_OUTSIDE_ASPECT"
        if not self.screen.point_inside(*q):
            return _fail(code, f"the {which} is not in the aspect A3", nearest_valid_deg=self._nearest_valid(q))
        if bits:
            why = ", ".join(reason_names(bits))
            return _fail(code, f"the {which} is not valid: {why}", nearest_valid_deg=self._nearest_valid(q))
        return None

    def validate(self, req: PlanRequest) -> tuple[np.ndarray, np.ndarray] | PlanResult:
        if req.planner not in PLANNERS:
            return _fail("INVALID_REQUEST", f"unknown planner {req.planner!r}; use one of {', '.join(PLANNERS)}")
        if req.metric not in METRICS:
            return _fail("INVALID_REQUEST", f"unknown metric {req.metric!r}; use one of {', '.join(METRICS)}")
        if not (isinstance(req.timeout, (int, float)) and math.isfinite(req.timeout) and 0 < req.timeout <= 60):
            return _fail("INVALID_REQUEST", "timeout must be in (0, 60] seconds")
        qs = []
        for name, q in (("start", req.q0), ("goal", self.home if req.qf is None else req.qf)):
            try:
                arr = np.asarray(q, dtype=float).reshape(-1)
            except (TypeError, ValueError):
                return _fail("INVALID_REQUEST", f"{name} must be three numbers")
            if arr.shape != (3,) or not np.all(np.isfinite(arr)):
                return _fail("INVALID_REQUEST", f"{name} must be three finite numbers, got {np.asarray(q).tolist()}")
            qs.append(arr)
        ends = np.vstack(qs)
        seeds, _ = self.certifier._seeds(ends)
        _, reasons, *_ = self.certifier.kernels.evaluate(ends, seeds, np.inf)
        for q, bits, which in zip(qs, reasons, ("start", "goal")):
            bad = self._endpoint_error(q, int(bits), which)
            if bad is not None:
                return bad
        return qs[0], qs[1]

    # ----- planning ------------------------------------------------------------------
    def plan(self, req: PlanRequest) -> PlanResult:
        t_start = time.perf_counter()
        checked = self.validate(req)
        if isinstance(checked, PlanResult):
            return checked
        q0, qf = checked
        deadline = t_start + req.timeout
        search_s = 0.0
        certify_s = 0.0
        attempts = 0

        def finish(wp: np.ndarray, morph: str, cert: Certificate) -> PlanResult:
            l2, linf = path_lengths(wp)
            wall = (time.perf_counter() - t_start) * 1e3
            return PlanResult(True, wp, morph, l2, linf, search_s * 1e3, certify_s * 1e3, wall, cert, attempts=attempts)

        def try_certify(wp: np.ndarray) -> Certificate:
            nonlocal certify_s, attempts
            attempts += 1
            t = time.perf_counter()
            cert = self.certifier.certify(wp)
            certify_s += time.perf_counter() - t
            return cert

        if np.linalg.norm(qf - q0) < 1e-9:
            wp = np.vstack([q0, qf])
            return finish(wp, "direct", try_certify(wp))
        use = req.planner
        if use in ("auto", "direct"):
            t = time.perf_counter()
            wp = np.vstack([q0, qf])
            grid_ok = bool(self.screen.paths_inside(wp[None])[0])
            search_s += time.perf_counter() - t
            if grid_ok:
                cert = try_certify(wp)
                if cert.ok:
                    return finish(wp, "direct", cert)
            if use == "direct":
                return _fail("NO_PATH", "the straight segment leaves A3")
        if use in ("auto", "heuristic"):
            t = time.perf_counter()
            best = search(self.screen, q0, qf, req.metric)
            search_s += time.perf_counter() - t
            if best is not None:
                cert = try_certify(best.waypoints)
                if cert.ok:
                    return finish(best.waypoints, best.morphology, cert)
                # The grid winner failed the exact check: try the next shortest candidates.
                t = time.perf_counter()
                others = ranked_candidates(self.screen, q0, qf, metric=req.metric)
                search_s += time.perf_counter() - t
                for cand in others:
                    if time.perf_counter() > deadline:
                        break
                    cert = try_certify(cand.waypoints)
                    if cert.ok:
                        return finish(cand.waypoints, cand.morphology, cert)
            if use == "heuristic":
                return _fail("NO_PATH", "no certified cis/trans path")
        if use in ("auto", "rrtconnect"):
            # In auto mode RRT-Connect gets at most AUTO_RRT_BUDGET_S (it solves the queries it
            # can in tens of ms; one it has not solved by then is in a thin part of A3), so the
            # complete grid geodesic behind it answers quickly.
            rrt_deadline = min(deadline, time.perf_counter() + AUTO_RRT_BUDGET_S) if use == "auto" else deadline
            for _ in range(3):
                budget = rrt_deadline - time.perf_counter()
                if budget <= 0.005:
                    break
                t = time.perf_counter()
                wp = rrt_connect(
                    self.screen, self.aspect.lower, self.aspect.centre(np.array(self.aspect.shape) - 1), q0, qf, budget, req.seed
                )
                search_s += time.perf_counter() - t
                if wp is None:
                    break
                cert = try_certify(wp)
                if cert.ok:
                    return finish(wp, "rrtconnect", cert)
            if use == "rrtconnect":
                return _fail("TIMEOUT", f"RRT-Connect found no certified path within {req.timeout} s")
        if time.perf_counter() > deadline:
            return _fail("TIMEOUT", f"no path within {req.timeout} s")
        t = time.perf_counter()
        paths = self._geodesic(q0, qf)
        search_s += time.perf_counter() - t
        for wp in paths:
            cert = try_certify(wp)
            if cert.ok:
                return finish(wp, "geodesic", cert)
        return _fail("NO_PATH", "no path passed certification")


def _collinear_pruned(pts: np.ndarray) -> np.ndarray:
    """Drop interior points of straight runs (the cell path moves along one axis at a time)."""
    if len(pts) <= 2:
        return pts
    d = np.diff(pts, axis=0)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    keep = np.concatenate([[True], np.abs(np.sum(d[1:] * d[:-1], axis=1) - 1) > 1e-9, [True]])
    return pts[keep]
