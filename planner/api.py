"""One-call planning API: PlanRequest in, PlanResult out, an error code for expected failures.

The pipeline (MoveIt-style): validate the request, run the requested planner, or for `auto`
the configured chain of planners (planner/planners, default direct -> paper heuristic ->
RRT-Connect -> grid geodesic), and certify every proposed path with the exact certifier.
A path is returned only after the certifier passed it. Everything is in SI units (rad, s);
`PlanResult.reply()` is the one wire shape of an outcome (schemas.messages.PlanReply).
`plan` keeps no state between calls but what its `GoalVerdicts` collaborator remembers, and
may run in several threads at once.
"""

from __future__ import annotations

import itertools
import math
import threading
import time
import zlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from planner.aspect import Aspect, GridScreen
from planner.certify import Certificate, Certifier
from planner.planners import AUTO, REGISTRY, AutoStep, Path, PathPlanner, PlanningSpace, Query
from planner.polyline import path_lengths
from planner.tube import Tube
from planner.tube_entry import ENTRY_REACH, EntrySearch
from planner.validity import ValidityChecker, reason_names
from schemas import messages as wire
from schemas.names import MAX_PLAN_TIMEOUT_S, METRICS, PLANNERS


@dataclass
class PlanRequest:
    q0: np.ndarray  # rad
    qf: np.ndarray | None = None  # rad; None = home Q_C
    planner: str = "auto"
    metric: str = "length"
    timeout: float = 1.0  # s, for the whole request
    seed: int | None = None  # None: derived from q0 and qf, so a request is reproducible

    @classmethod
    def of(cls, msg: wire.PlanRequestMsg, q0: np.ndarray) -> PlanRequest:
        """The request a wire query asks for, from q0 (the query's own, or the caller's
        default when it gives none)."""
        qf = None if msg.qf is None else np.asarray(msg.qf)
        return cls(np.asarray(q0), qf, msg.planner, msg.metric, msg.timeout, msg.seed)


@dataclass
class PlanError:
    code: str
    message: str
    nearest_valid: list[float] | None = None  # rad: for an end outside A3, the nearest A3 cell's centre


@dataclass
class PlanResult:
    ok: bool
    waypoints: np.ndarray | None = None  # (K, 3) rad
    morphology: str | None = None  # schemas.names.MORPHOLOGIES
    length_l2: float = math.nan  # rad
    length_linf_sum: float = math.nan  # rad; sum of per-segment max joint travel (motion time)
    search_ms: float = math.nan
    certify_ms: float = math.nan
    wall_ms: float = math.nan  # the whole request: validation, search, certification
    certificate: Certificate | None = None
    error: PlanError | None = None
    attempts: int = 0

    def reply(self) -> wire.PlanReply | wire.ErrorReply:
        """The outcome as the planner service sends it and `qspm plan` prints it (SI units)."""
        if not self.ok:
            assert self.error is not None
            e = self.error
            return wire.ErrorReply(error=wire.ErrorInfo(e.code, e.message, e.nearest_valid))
        c = self.certificate
        certificate = wire.Certificate(
            samples=c.samples,
            spacing=c.spacing,
            min_eta=c.min_eta,
            min_clearance_mm=c.min_clearance_mm,
            continuous_clearance_mm=c.continuous_clearance_mm,
            fcl_min_clearance_mm=c.fcl_min_clearance_mm,
            cells=c.cells,
            exact_parts=c.exact_parts,
            by_cells=min(1.0, c.by_cells),
            tube=c.tube,
        )
        return wire.PlanReply(
            waypoints=self.waypoints.tolist(),
            morphology=self.morphology,
            length=self.length_l2,
            length_linf_sum=self.length_linf_sum,
            search_ms=self.search_ms,
            certify_ms=self.certify_ms,
            wall_ms=self.wall_ms,
            certificate=certificate,
        )


def request_seed(ends: bytes) -> int:
    """A seed derived from the query itself, its start's and goal's float64 bytes (stable
    across processes, unlike hash(); CRC-32, because a cryptographic hash would be a visible
    share of a direct plan)."""
    return zlib.crc32(ends) & 0x7FFFFFFF


def _fail(code: str, message: str, nearest_valid: list[float] | None = None) -> PlanResult:
    return PlanResult(False, error=PlanError(code, message, nearest_valid))


# Planners that only propose paths through the grid screen and are bounded in time: before
# one of them a start inside the screen need not be checked exactly (see Planner.plan).
SCREENED_PLANNERS = ("direct", "heuristic")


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
    check may be deferred (Planner.plan): `start_error()` runs it on first use and remembers
    its answer, None for a valid start."""

    __slots__ = ("start", "goal", "both", "start_inside", "goal_inside", "_planner", "_pending", "_error")

    def __init__(self, planner: Planner, ends: np.ndarray, both: bytes, inside: list[int], start_checked: bool) -> None:
        self.start, self.goal = ends
        self.both = both  # the six float64s' bytes: the goal's verdict key, the request's seed
        self.start_inside, self.goal_inside = inside  # whether the grid screen holds each end's cell
        self._planner, self._pending, self._error = planner, not start_checked, None

    @property
    def start_checked(self) -> bool:
        return not self._pending

    def start_error(self) -> PlanResult | None:
        if self._pending:
            self._pending = False
            self._error = self._planner._check_start(self.start)
        return self._error


class _Timer:
    """Search and certification time of one request (one instance per call: thread-safe)."""

    def __init__(self, certifier: Certifier) -> None:
        self.t0 = time.perf_counter()
        self.search_s = self.certify_s = 0.0
        self.attempts = 0
        self.certifier = certifier

    def certify(self, path: Path) -> Certificate:
        self.attempts += 1
        t = time.perf_counter()
        cert = self.certifier.certify(path.waypoints)
        self.certify_s += time.perf_counter() - t
        return cert

    def result(self, path: Path, cert: Certificate) -> PlanResult:
        l2, linf = path_lengths(path.waypoints)
        wall = (time.perf_counter() - self.t0) * 1e3
        return PlanResult(
            True,
            path.waypoints,
            path.morphology,
            l2,
            linf,
            self.search_s * 1e3,
            self.certify_s * 1e3,
            wall,
            cert,
            attempts=self.attempts,
        )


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
        self._entries: EntrySearch | None = None
        self.aspect = aspect
        self.screen = GridScreen(aspect, name="a3")
        self.certifier = Certifier(checker, aspect)
        self.home = checker.geometry.q_home
        self.auto = {metric: tuple(steps) for metric, steps in auto.items()}  # one chain per metric
        space = PlanningSpace(aspect, self.screen, self.home, checker.geometry)
        self.planners: dict[str, PathPlanner] = {name: cls(space) for name, cls in REGISTRY.items()}
        self.verdicts = GoalVerdicts() if verdicts is None else verdicts
        self._boundary_tree = None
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
            self.planners["direct"].solve(Query(q0, self.home), math.inf)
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
            _ = self._entry_search  # its masks

    # ----- input validation ----------------------------------------------------------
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
            return _fail(code, f"the {which} is not in the aspect A3", self._nearest_valid(q))
        if bits:
            return _fail(code, f"the {which} is not valid: {', '.join(reason_names(bits))}", self._nearest_valid(q))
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
        return Ends(self, ends, both, inside, start_checked=not defer)

    def _request_error(self, req: PlanRequest) -> PlanResult | None:
        """The request's own fields (not its ends): the error, or None."""
        if req.planner not in PLANNERS:
            return _fail("INVALID_REQUEST", f"unknown planner {req.planner!r}; use one of {', '.join(PLANNERS)}")
        if req.metric not in METRICS:
            return _fail("INVALID_REQUEST", f"unknown metric {req.metric!r}; use one of {', '.join(METRICS)}")
        timeout = req.timeout
        if not (isinstance(timeout, (int, float)) and math.isfinite(timeout) and 0 < timeout <= MAX_PLAN_TIMEOUT_S):
            return _fail("INVALID_REQUEST", f"timeout must be in (0, {MAX_PLAN_TIMEOUT_S:g}] seconds")
        if req.seed is not None and (isinstance(req.seed, bool) or not isinstance(req.seed, int) or req.seed < 0):
            return _fail("INVALID_REQUEST", "seed must be a non-negative integer")
        return None

    def _start_verdict(self, start: np.ndarray) -> tuple[int, int]:
        """The start's exact check alone: (found, reason bits)."""
        (found,), (reasons,), _ = self.certifier.check_ends(start[None], self.screen, start=True, goal=False)
        return found, reasons

    def _check_start(self, start: np.ndarray) -> PlanResult | None:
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
                return _fail("INVALID_REQUEST", f"{name} must be three numbers")
            if arr.shape != (3,):
                return _fail("INVALID_REQUEST", f"{name} must be three finite numbers, got {np.asarray(q).tolist()}")
            ends[row] = arr
        flat = ends.ravel().tolist()
        if not all(math.isfinite(x) for x in flat):
            name, q = ("start", q0) if not all(math.isfinite(x) for x in flat[:3]) else ("goal", qf)
            return _fail("INVALID_REQUEST", f"{name} must be three finite numbers, got {np.asarray(q).tolist()}")
        return ends

    # ----- planning ------------------------------------------------------------------
    def plan(self, req: PlanRequest) -> PlanResult:
        """The certified path (plan_path); with a tube, in its tube where one fits: the path
        itself if its tube certifies, else one planned through the cells that leave a tube's
        room (Aspect.deep, joined to the ends in their tapers), else the path alone (its
        certificate's tube 0). A goal that leaves the device no room to settle in A3 is refused
        (GOAL_NEAR_BOUNDARY)."""
        found = self.plan_path(req)
        if self.tube is None or not found.ok:
            return found
        if (bad := self._goal_room(found.waypoints[-1])) is not None:
            return bad
        return self._in_tube(req, found)

    def plan_path(self, req: PlanRequest) -> PlanResult:
        """validate -> chain of planners -> certify. The start's exact check (a noticeable
        share of a direct plan) is deferred while only SCREENED_PLANNERS run, for a start
        inside the grid screen: a path they propose is certified, and a certified path is
        valid at every state, its start included (the certifier checks what the exact check
        does, with margins). Before any other planner, or when they find nothing, the start
        is checked after all, and an invalid one gets the error validate() gives."""
        timer = _Timer(self.certifier)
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
                return ends.start_error() or _fail("TIMEOUT", f"no path within {req.timeout} s")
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
        query = Query(start, goal, req.metric, seed)
        for step in self.auto[req.metric] if req.planner == "auto" else (AutoStep(req.planner),):
            if not step.precomputed_only or self.planners[step.planner].precomputed_for(query):
                yield step, query

    def _stay(self, ends: Ends, timer: _Timer) -> PlanResult:
        """Start equal to goal: the one-point path, certified."""
        path = Path(np.vstack([ends.start, ends.goal]), "direct")
        cert = timer.certify(path)
        if cert.ok:
            return timer.result(path, cert)
        return ends.start_error() or _fail("NO_PATH", "no path passed certification")

    def _nothing_found(self, req: PlanRequest) -> PlanResult:
        if req.planner == "auto":
            return _fail("NO_PATH", "no path passed certification")
        p = self.planners[req.planner]
        timeout = f" (timeout {req.timeout} s)" if p.failure_code == "TIMEOUT" else ""
        return _fail(p.failure_code, p.failure_message + timeout)

    def _grid_end(self, q: np.ndarray, inside: bool | None = None) -> np.ndarray:
        """Where the planners start from an end: the end itself if the grid screen holds its
        cell (inside; None: look it up), else the nearest A3 cell's centre next to it
        (Aspect.entry)."""
        if inside or (inside is None and self.screen.point_inside(*q.tolist())):
            return q
        entry = self.aspect.entry(q)
        return q if entry is None else entry

    def _run(self, planner: PathPlanner, query: Query, deadline: float, timer: _Timer, ends: Ends) -> PlanResult | None:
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

    # ----- the execution tube ------------------------------------------------------------
    @property
    def deep(self) -> Planner:
        """The planner over Aspect.deep (made on first use, its fields once per grid)."""
        with self._lock:
            if self._deep is None:
                self._deep = Planner(self.checker, self.aspect.deep, self.auto)
            return self._deep

    def _certify_tube(self, wp: np.ndarray) -> Certificate:
        along, radius = self.tube.along(wp)
        return self.certifier.certify(along, radius)

    def _in_tube(self, req: PlanRequest, found: PlanResult) -> PlanResult:
        t0 = time.perf_counter()
        cert = self._certify_tube(found.waypoints)
        if cert.ok:
            return _with(found, found.waypoints, found.morphology, cert, t0)
        detour = self._detour(req, found, t0)
        return detour if detour is not None else found

    def _goal_room(self, goal: np.ndarray) -> PlanResult | None:
        """As the device comes to rest at its goal it may stray from its curve by up to the
        tube's goal room (Tube.goal_room: the execution monitor's limit, an encoder step and the
        chord): every state that near the goal must be certified in A3, or the device may end
        outside it. The error's hint is the nearest cell centre that leaves that room."""
        ball = np.array([self.tube.goal_room])
        cert = self.certifier.certify(goal[None, :], ball)
        if cert.ok:
            return None
        return _fail(
            "GOAL_NEAR_BOUNDARY",
            f"the goal leaves the device no room to settle: it may stray up to {math.degrees(self.tube.goal_room):.3f} "
            f"deg as it comes to rest there, and not all states that near are certified in A3 ({cert.failure}); "
            "it could come to rest outside A3",
            self._goal_with_room(goal, ball),
        )

    def _goal_with_room(self, goal: np.ndarray, ball: np.ndarray) -> list[float] | None:
        """The nearest certified cell centre (of the GOAL_HINT_TRIES nearest within ENTRY_REACH
        cells) whose ball certifies, else the nearest deep cell centre there (always room)."""
        a = self.aspect
        cells = self._cells_near(goal)
        centres = a.centre(cells[a.certified_flat[np.ravel_multi_index(cells.T, a.shape)]])
        for c in centres[np.argsort(np.linalg.norm(centres - goal, axis=1))][:GOAL_HINT_TRIES]:
            if self.certifier.certify(c[None, :], ball).ok:
                return c.tolist()
        deep = centres[self.deep.screen.inside(centres)]
        return deep[np.argmin(np.linalg.norm(deep - goal, axis=1))].tolist() if len(deep) else None

    def _detour(self, req: PlanRequest, found: PlanResult, t0: float) -> PlanResult | None:
        """A path through Aspect.deep between entries near the two ends, certified in the tube."""
        start, goal = found.waypoints[0], found.waypoints[-1]
        head = self._entry(start, (start, goal))
        tail = None if head is None else self._entry(goal, (start, goal))
        if head is None or tail is None:
            return None
        left = req.timeout - (time.perf_counter() - t0) - found.wall_ms / 1e3
        if left <= 0:
            return None
        inner = self.deep.plan_path(
            PlanRequest(head[-1], tail[-1], "auto", req.metric, min(left, req.timeout), req.seed)
        )
        if not inner.ok:
            return None
        wp = np.vstack([head[:-1], inner.waypoints, tail[::-1][1:]])
        keep = np.ones(len(wp), dtype=bool)
        keep[1:] = np.any(wp[1:] != wp[:-1], axis=1)
        wp = wp[keep]
        cert = self._certify_tube(wp)
        return _with(found, wp, inner.morphology, cert, t0) if cert.ok else None

    def _entry(self, q: np.ndarray, ends: tuple[np.ndarray, np.ndarray]) -> np.ndarray | None:
        """A polyline from the end q into Aspect.deep (q first, a deep point last) certified in
        the tube as the move from ends[0] to ends[1] will have it: [q] if q's cell is deep; else
        the first that certifies of: a straight segment to one of the ENTRY_TRIES nearest deep
        cell centres within ENTRY_REACH cells, one of the grid paths EntrySearch finds there,
        and the same after an escape leg away from ∂A3 (_escapes); None if none does."""
        if self.deep.screen.point_inside(*q.tolist()):
            return q[None, :]
        entry = next(self._entries_from(q, np.empty((0, 3)), ends, ENTRY_TRIES), None)
        if entry is not None:
            return entry
        for p in self._escapes(q):  # first away from ∂A3, then into the deep cells
            leg = np.vstack([q, p])
            if not self.certifier.certify(*self.tube.along(leg, ends=ends)).ok:
                continue
            if self.deep.screen.point_inside(*p.tolist()):
                return leg
            entry = next(self._entries_from(p, q[None, :], ends, ENTRY_TRIES // 4), None)
            if entry is not None:
                return entry
        return None

    def _entries_from(self, p: np.ndarray, before: np.ndarray, ends, tries: int):
        """The polylines `before` + p -> a deep point that certify in the move's tube: straight
        to the `tries` nearest deep cell centres within ENTRY_REACH cells, then EntrySearch's."""
        centres = self.aspect.centre(self._cells_near(p))
        centres = centres[self.deep.screen.inside(centres)]
        order = np.argsort(np.linalg.norm(centres - p, axis=1))[:tries]
        straight = (np.vstack([p, c]) for c in centres[order])

        def searched():  # the search runs only once every straight entry failed
            yield from self._entry_search.paths(p, self.tube.slope, self.tube.radius)

        for poly in itertools.chain(straight, searched()):
            whole = np.vstack([before, poly])
            if self.certifier.certify(*self.tube.along(whole, ends=ends)).ok:
                yield whole

    def _cells_near(self, q: np.ndarray) -> np.ndarray:
        """The grid cells (N, 3) within ENTRY_REACH cells of q's on every axis, inside the grid:
        where an end looks for a way into the deep cells, or a goal for one with room."""
        a = self.aspect
        r = np.arange(-ENTRY_REACH, ENTRY_REACH + 1)
        cells = a.index_of(q)[0] + np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1).reshape(-1, 3)
        return cells[np.all((cells >= 0) & (cells < np.array(a.shape)), axis=1)]

    def _escapes(self, q: np.ndarray) -> np.ndarray:
        """Points ESCAPE_DEG from q in the ESCAPE_TRIES directions (of a spread of ESCAPE_DIRECTIONS)
        whose states are the farthest from ∂A3 by the exact check (clearance beyond the margin in
        units of 10 mm, η beyond its threshold in units of 0.1: the smaller), best first: where
        ∂A3 is near an end, a tube grows fastest along the steepest way out."""
        pts = q + math.radians(ESCAPE_DEG) * _sphere(ESCAPE_DIRECTIONS)
        seeds, found = self.aspect.seeds(pts)
        pts, seeds = pts[found], seeds[found]
        if not len(pts):
            return pts
        r, assembled = self.checker.kin.fk_newton(pts, seeds)
        ev = self.checker.evaluate(pts, r, assembled, exact_clearance=True)
        g = self.checker.geometry
        slack = np.minimum((ev.clearance_mm - g.margin_mm) / 10.0, (ev.eta - g.eta_threshold) / 0.1)
        slack = np.where(ev.reasons == 0, slack, -np.inf)
        order = np.argsort(-slack)[:ESCAPE_TRIES]
        return pts[order[np.isfinite(slack[order])]]

    @property
    def _entry_search(self) -> EntrySearch:
        """Grid paths into the deep cells (made on first use)."""
        deep = self.deep
        with self._lock:
            if self._entries is None:
                self._entries = EntrySearch(self.aspect, deep.aspect.certified_flat)
            return self._entries


ENTRY_TRIES = 32  # the nearest deep cells tried, each one straight segment certified in the tube
GOAL_HINT_TRIES = 16  # cell centres tried for a goal with room to settle, nearest first
ESCAPE_DEG = 2.0  # an escape leg's length: where the taper has grown to most of a tube
ESCAPE_DIRECTIONS = 64
ESCAPE_TRIES = 4


def _sphere(n: int) -> np.ndarray:
    """n unit vectors spread evenly over the sphere (a Fibonacci lattice)."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    rxy = np.sqrt(1.0 - z * z)
    return np.stack([rxy * np.cos(phi), rxy * np.sin(phi), z], axis=1)


def _with(found: PlanResult, wp: np.ndarray, morphology: str, cert: Certificate, t0: float) -> PlanResult:
    """found, with the path and tube certificate of its tube step (and that step's time)."""
    extra = (time.perf_counter() - t0) * 1e3
    l2, linf = path_lengths(wp)
    return PlanResult(
        True,
        wp,
        morphology,
        l2,
        linf,
        found.search_ms,
        found.certify_ms + extra,
        found.wall_ms + extra,
        cert,
        attempts=found.attempts + 1,
    )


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
