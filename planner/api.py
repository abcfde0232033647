"""One-call planning API: PlanRequest in, PlanResult out, an error code for expected failures.

The pipeline (MoveIt-style), one stage a module: validate the request (planner/validation.py),
run the requested planner, or for `auto` the configured chain of planners (planner/planners,
default direct -> paper heuristic -> RRT-Connect -> grid geodesic), certify every proposed
path with the exact certifier (planner/certify.py), and with a tube fit the path into its
execution tube (planner/fitting.py).
A path is returned only after the certifier passed it. Everything is in SI units (rad, s);
`PlanResult.reply()` is the one wire shape of an outcome (schemas.messages.PlanReply).
`plan` keeps no state between calls but what its `GoalVerdicts` collaborator remembers, and
may run in several threads at once.
"""

from __future__ import annotations

import math
import threading
import time
import zlib
from collections.abc import Sequence

import numpy as np

from planner.aspect import Aspect
from planner.certify import Certifier
from planner.fitting import TubeFitting
from planner.outcome import PlanError, PlanRequest, PlanResult, PlanTimer, failure
from planner.planners import AUTO, REGISTRY, AutoStep, Path, PathPlanner, PlanningSpace, SearchQuery
from planner.screen import GridScreen
from planner.tube import Tube
from planner.validation import Ends, EndsValidator, GoalVerdicts
from planner.validity import ValidityChecker

__all__ = ["Planner", "PlanRequest", "PlanResult", "PlanError", "GoalVerdicts", "request_seed"]


def request_seed(ends: bytes) -> int:
    """A seed derived from the query itself, its start's and goal's float64 bytes (stable
    across processes, unlike hash(); CRC-32, because a cryptographic hash would be a visible
    share of a direct plan)."""
    return zlib.crc32(ends) & 0x7FFFFFFF


# Planners that only propose paths through the grid screen and are bounded in time: before
# one of them a start inside the screen need not be checked exactly (see Planner.plan).
SCREENED_PLANNERS = ("direct", "heuristic")


class Planner:
    """The pipeline over one checker and aspect: validation, planners, certification."""

    def __init__(
        self,
        checker: ValidityChecker,
        aspect: Aspect,
        auto: dict[str, Sequence[AutoStep]] = AUTO,
        verdicts: GoalVerdicts | None = None,
        tube: Tube | None = None,
    ) -> None:
        self.checker = checker
        self.tube = tube  # certify answers in this execution tube where one fits (None: the path alone)
        self._deep: Planner | None = None
        self.aspect = aspect
        self.screen = GridScreen(aspect, name="a3")
        self.certifier = Certifier(checker, aspect)
        self.home = checker.geometry.q_home
        self.auto = {metric: tuple(steps) for metric, steps in auto.items()}  # one chain per metric
        space = PlanningSpace(aspect, self.screen, self.home, checker.geometry)
        self.planners: dict[str, PathPlanner] = {name: cls(space) for name, cls in REGISTRY.items()}
        self.verdicts = GoalVerdicts() if verdicts is None else verdicts
        self.validator = EndsValidator(aspect, self.screen, self.certifier, self.home, self.verdicts)
        self.fitting = None if tube is None else TubeFitting(tube, self.certifier, checker, aspect, lambda: self.deep)
        self._lock = threading.Lock()

    def compile_kernels(self) -> None:
        """Every compiled kernel a request may need (the certifier's, the validity checks',
        OMPL's first load), and nothing that builds fields: what a one-shot command runs
        before its request's deadline starts, so compilation never times a request out.
        Seconds once per install (numba caches the machine code), then a fraction of one."""
        q0 = self.home + np.radians([5.0, -5.0, 5.0])
        self.validate(PlanRequest(q0))
        self.certifier.compile(q0, self.home)
        from planner.planners.rrt import rrt_connect

        # The grid screens the direct and cis/trans searches run (screen kernels only: no field).
        if "direct" in self.planners:
            self.planners["direct"].solve(SearchQuery(q0, self.home), math.inf)
        if "heuristic" in self.planners:
            self.planners["heuristic"].warm_up()
        rrt = self.planners.get("rrtconnect")
        if rrt is not None:
            rrt_connect(rrt.space, q0, self.home, 0.05, 1)

    def warm_up(self) -> None:
        """Pay the one-time costs now instead of on the first request that needs them: every
        compiled kernel and the fields to Q_C (mapped from the cache once made). Services call
        this at start."""
        for p in self.planners.values():
            p.warm_up()
        self.compile_kernels()
        if self.tube is not None:
            self.deep.warm_up()  # its fields too, and the tube's bounds
            self.certifier.compile(self.home + np.radians([5.0, -5.0, 5.0]), self.home, tube=True)
            _ = self.fitting.entry_search  # its masks

    def validate(self, req: PlanRequest, defer_start: bool = False) -> Ends | PlanResult:
        """The request's ends, each an exactly valid state of A3, or the error (EndsValidator)."""
        return self.validator.validate(req, defer_start)

    # ----- planning ------------------------------------------------------------------
    def plan(self, req: PlanRequest) -> PlanResult:
        """The certified path (plan_path); with a tube, in its tube where one fits: the path
        itself if its tube certifies, else one planned through the cells that leave a tube's
        room (Aspect.deep, joined to the ends in their tapers), else the path alone (its
        certificate's tube 0). A goal that leaves the device no room to settle in A3 is refused
        (GOAL_NEAR_BOUNDARY)."""
        found = self.plan_path(req)
        if self.fitting is None or not found.ok:
            return found
        if (bad := self.fitting.goal_room(found.waypoints[-1])) is not None:
            return bad
        return self.fitting.in_tube(req, found)

    def plan_path(self, req: PlanRequest) -> PlanResult:
        """validate -> chain of planners -> certify. The start's exact check (a noticeable
        share of a direct plan) is deferred while only SCREENED_PLANNERS run, for a start
        inside the grid screen: a path they propose is certified, and a certified path is
        valid at every state, its start included (the certifier checks what the exact check
        does, with margins). Before any other planner, or when they find nothing, the start
        is checked after all, and an invalid one gets the error validate() gives."""
        timer = PlanTimer(self.certifier)
        ends = self.validate(req, defer_start=req.planner == "auto" or req.planner in SCREENED_PLANNERS)
        if isinstance(ends, PlanResult):
            return ends  # a bad request, start or goal
        if math.dist(ends.start.tolist(), ends.goal.tolist()) < 1e-9:
            return self._stay(ends, timer)
        deadline = timer.t0 + req.timeout
        for step, query in self._chain(req, ends):
            if step.planner not in SCREENED_PLANNERS and (bad := ends.start_error()) is not None:
                return bad  # the other planners search from the start: it must be valid
            now = time.perf_counter()
            if now > deadline:
                return ends.start_error() or failure("TIMEOUT", f"no path within {req.timeout} s")
            step_deadline = deadline if step.budget_s is None else min(deadline, now + step.budget_s)
            if (found := self._run(self.planners[step.planner], query, step_deadline, timer, ends)) is not None:
                return found  # certified
        return ends.start_error() or self._nothing_found(req)

    def _chain(self, req: PlanRequest, ends: Ends):
        """The planners to run, in order, each with the query it gets. Planners search the
        grid: an end whose own cell the grid left out (next to an A3 cell, Aspect.touches) is
        planned from that neighbour's centre and joined exactly (_joined)."""
        seed = request_seed(ends.both) if req.seed is None else int(req.seed)
        start, goal = self._grid_end(ends.start, ends.start_inside), self._grid_end(ends.goal, ends.goal_inside)
        query = SearchQuery(start, goal, req.metric, seed)
        for step in self.auto[req.metric] if req.planner == "auto" else (AutoStep(req.planner),):
            if not step.precomputed_only or self.planners[step.planner].precomputed_for(query):
                yield step, query

    def _stay(self, ends: Ends, timer: PlanTimer) -> PlanResult:
        """Start equal to goal: the one-point path, certified."""
        path = Path(np.vstack([ends.start, ends.goal]), "direct")
        cert = timer.certify(path)
        if cert.ok:
            return timer.result(path, cert)
        return ends.start_error() or failure("NO_PATH", "no path passed certification")

    def _nothing_found(self, req: PlanRequest) -> PlanResult:
        if req.planner == "auto":
            return failure("NO_PATH", "no path passed certification")
        p = self.planners[req.planner]
        timeout = f" (timeout {req.timeout} s)" if p.failure_code == "TIMEOUT" else ""
        return failure(p.failure_code, p.failure_message + timeout)

    def _grid_end(self, q: np.ndarray, inside: bool | None = None) -> np.ndarray:
        """Where the planners start from an end: the end itself if the grid screen holds its
        cell (inside; None: look it up), else the nearest A3 cell's centre next to it
        (Aspect.entry)."""
        if inside or (inside is None and self.screen.point_inside(*q.tolist())):
            return q
        entry = self.aspect.entry(q)
        return q if entry is None else entry

    def _run(
        self, planner: PathPlanner, query: SearchQuery, deadline: float, timer: PlanTimer, ends: Ends
    ) -> PlanResult | None:
        """One planner: its path, then (only if that fails certification) its alternatives,
        until one is certified. Search time is what the planner takes to propose."""
        exact = (ends.start, ends.goal)
        stream = (joined for path in planner.proposals(query, deadline) for joined in _joined(path, exact))
        while True:
            t = time.perf_counter()
            path = next(stream, None)
            timer.search_s += time.perf_counter() - t
            if path is None:
                return None
            cert = timer.certify(path)
            if cert.ok:
                return timer.result(path, cert)

    @property
    def deep(self) -> Planner:
        """The planner over Aspect.deep (made on first use, its fields once per grid)."""
        with self._lock:
            if self._deep is None:
                self._deep = Planner(self.checker, self.aspect.deep, self.auto)
            return self._deep


def _joined(path: Path, ends: tuple[np.ndarray, np.ndarray]):
    """The path with its grid ends replaced by the request's exact ends; where they differ,
    also with the exact ends added in front of / after the grid ends (certified either way)."""
    q0, qf = ends
    wp = path.waypoints
    first_same, last_same = wp[0].tolist() == q0.tolist(), wp[-1].tolist() == qf.tolist()  # (cheaper than array_equal)
    if first_same and last_same:
        yield path
        return
    swapped = wp.copy()
    swapped[0], swapped[-1] = q0, qf
    yield Path(swapped, path.morphology)
    head = [] if first_same else [q0]
    tail = [] if last_same else [qf]
    yield Path(np.vstack([*head, wp, *tail]), path.morphology)
