"""The planner's first stage: a request's fields and ends checked before any search, each
end an exactly valid state of A3, or a precise error with the nearest valid state."""

from __future__ import annotations

import math
import threading
from collections.abc import Callable

import numpy as np

from planner.aspect import Aspect
from planner.certify import Certifier
from planner.outcome import PlanRequest, PlanResult, failure
from planner.screen import GridScreen
from planner.validity import reason_names
from schemas.names import MAX_PLAN_TIMEOUT_S, METRICS, PLANNERS


class GoalVerdicts:
    """The exact check's verdict on goals already seen: (reason bits, touches A3) by the
    goal's float64 bytes. A state's validity depends on nothing else (one checker, one fixed
    geometry), and the goal is usually one of a few (Q_C for every reset). A collaborator the
    Planner is given, bounded and safe to share between threads."""

    def __init__(self, capacity: int = 4096) -> None:
        self.capacity = capacity  # a few hundred kB at most
        self._verdicts: dict[bytes, tuple[int, bool]] = {}
        self._lock = threading.Lock()

    def get(self, goal: bytes) -> tuple[int, bool] | None:
        return self._verdicts.get(goal)  # one dict read: atomic

    def put(self, goal: bytes, verdict: tuple[int, bool]) -> None:
        with self._lock:
            if len(self._verdicts) < self.capacity:
                self._verdicts[goal] = verdict


class Ends:
    """A request's validated ends (rad). The goal has been checked exactly; the start's exact
    check may be deferred (Planner.plan_path): `start_error()` runs it on first use and remembers
    its answer, None for a valid start."""

    __slots__ = ("start", "goal", "both", "start_inside", "goal_inside", "_check_start", "_pending", "_error")

    def __init__(
        self,
        check_start: Callable[[np.ndarray], PlanResult | None],
        ends: np.ndarray,
        both: bytes,
        inside: list[int],
        start_checked: bool,
    ) -> None:
        self.start, self.goal = ends
        self.both = both  # the six float64s' bytes: the goal's verdict key, the request's seed
        self.start_inside, self.goal_inside = inside  # whether the grid screen holds each end's cell
        self._check_start, self._pending, self._error = check_start, not start_checked, None

    @property
    def start_checked(self) -> bool:
        return not self._pending

    def start_error(self) -> PlanResult | None:
        if self._pending:
            self._pending = False
            self._error = self._check_start(self.start)
        return self._error


class EndsValidator:
    """Validation over one aspect and certifier (safe to share between threads)."""

    def __init__(
        self, aspect: Aspect, screen: GridScreen, certifier: Certifier, home: np.ndarray, verdicts: GoalVerdicts
    ) -> None:
        self.aspect, self.screen, self.certifier, self.home, self.verdicts = aspect, screen, certifier, home, verdicts
        self._boundary_tree = None
        self._lock = threading.Lock()

    def _nearest_valid(self, q: np.ndarray) -> list[float]:
        """The centre of the nearest A3 cell, rad (a hint for the caller). For a state
        outside A3 that is a boundary cell: a KD-tree over those, built on first use."""
        with self._lock:
            if self._boundary_tree is None:
                from scipy.spatial import cKDTree

                cells = self.aspect.boundary_cells()
                centres = self.aspect.centre(np.stack(np.unravel_index(cells, self.aspect.shape), axis=1))
                self._boundary_tree = (cKDTree(centres), centres)
            tree, centres = self._boundary_tree
        _, k = tree.query(q)
        if k == len(centres):  # no neighbour at a finite distance (|q| near the float range)
            a = self.aspect
            _, k = tree.query(np.clip(q, a.lower, a.lower + (np.array(a.shape) - 1) * a.resolution))
        return centres[int(k)].tolist()

    def _endpoint_error(self, q: np.ndarray, bits: int, touches: bool, which: str) -> PlanResult | None:
        """The start or goal must be an exactly valid state inside A3 (the certifier checks
        it again as part of the path; this is for a precise error before any search).
        `touches`: its cell or a neighbour is an A3 cell (Aspect.touches)."""
        code = "START_OUTSIDE_ASPECT" if which == "start" else "GOAL_OUTSIDE_ASPECT"
        if not touches:
            return failure(code, f"the {which} is not in the aspect A3", self._nearest_valid(q))
        if bits:
            return failure(code, f"the {which} is not valid: {', '.join(reason_names(bits))}", self._nearest_valid(q))
        return None

    def validate(self, req: PlanRequest, defer_start: bool = False) -> Ends | PlanResult:
        """The request's ends, each an exactly valid state of A3, or the error, from one
        compiled call. With defer_start, a start whose cell the grid screen holds is not
        checked yet when the goal's verdict is known and valid (Ends.start_error checks it)."""
        if (bad := self._request_error(req)) is not None:
            return bad
        ends = self._parse_ends(req)
        if isinstance(ends, PlanResult):
            return ends
        both = ends.tobytes()  # start then goal, 24 bytes each
        verdict = self.verdicts.get(both[24:])
        # (only behind a valid goal: when both are invalid, the start's error comes first)
        defer = defer_start and verdict is not None and not verdict[0] and verdict[1]
        found, reasons, inside = self.certifier.check_ends(ends, self.screen, start=not defer, goal=verdict is None)
        if defer and not inside[0]:  # the planners cannot start from it: checked now after all
            found[0], reasons[0] = self._start_verdict(ends[0])
            defer = False
        if verdict is None:
            verdict = (reasons[1], bool(found[1]))
            self.verdicts.put(both[24:], verdict)
        if reasons[0] or not found[0] or verdict[0] or not verdict[1]:
            for q, bits, touches, which in (
                (ends[0], reasons[0], bool(found[0]), "start"),
                (ends[1], *verdict, "goal"),
            ):
                if (bad := self._endpoint_error(q, bits, touches, which)) is not None:
                    return bad
        return Ends(self.check_start, ends, both, inside, start_checked=not defer)

    def _request_error(self, req: PlanRequest) -> PlanResult | None:
        """The request's own fields (not its ends): the error, or None."""
        if req.planner not in PLANNERS:
            return failure("INVALID_REQUEST", f"unknown planner {req.planner!r}; use one of {', '.join(PLANNERS)}")
        if req.metric not in METRICS:
            return failure("INVALID_REQUEST", f"unknown metric {req.metric!r}; use one of {', '.join(METRICS)}")
        timeout = req.timeout
        if not (isinstance(timeout, (int, float)) and math.isfinite(timeout) and 0 < timeout <= MAX_PLAN_TIMEOUT_S):
            return failure("INVALID_REQUEST", f"timeout must be in (0, {MAX_PLAN_TIMEOUT_S:g}] seconds")
        if req.seed is not None and (isinstance(req.seed, bool) or not isinstance(req.seed, int) or req.seed < 0):
            return failure("INVALID_REQUEST", "seed must be a non-negative integer")
        return None

    def _start_verdict(self, start: np.ndarray) -> tuple[int, int]:
        """The start's exact check alone: (found, reason bits)."""
        (found,), (reasons,), _ = self.certifier.check_ends(start[None], self.screen, start=True, goal=False)
        return found, reasons

    def check_start(self, start: np.ndarray) -> PlanResult | None:
        """The deferred exact check of the start (Ends.start_error): its error, or None."""
        found, reasons = self._start_verdict(start)
        return self._endpoint_error(start, reasons, bool(found), "start")

    def _parse_ends(self, req: PlanRequest) -> np.ndarray | PlanResult:
        """Start and goal as one (2, 3) array of finite floats, or the error that says which
        is not."""
        q0, qf = req.q0, self.home if req.qf is None else req.qf
        if (
            type(q0) is np.ndarray
            and type(qf) is np.ndarray
            and q0.shape == qf.shape == (3,)
            and q0.dtype == qf.dtype == float
        ):
            flat = q0.tolist() + qf.tolist()  # the common case, without a conversion
            # A NaN or an infinity anywhere makes the sum non-finite (so does an overflow of
            # finite numbers, which the long way below then lets through).
            if math.isfinite(sum(flat)):
                return np.array(flat).reshape(2, 3)
        ends = np.empty((2, 3))
        for row, (name, q) in enumerate((("start", q0), ("goal", qf))):
            try:
                arr = np.asarray(q, dtype=float).reshape(-1)
            except (TypeError, ValueError):
                return failure("INVALID_REQUEST", f"{name} must be three numbers")
            if arr.shape != (3,):
                return failure("INVALID_REQUEST", f"{name} must be three finite numbers, got {np.asarray(q).tolist()}")
            ends[row] = arr
        flat = ends.ravel().tolist()
        if not all(math.isfinite(x) for x in flat):
            name, q = ("start", q0) if not all(math.isfinite(x) for x in flat[:3]) else ("goal", qf)
            return failure("INVALID_REQUEST", f"{name} must be three finite numbers, got {np.asarray(q).tolist()}")
        return ends
