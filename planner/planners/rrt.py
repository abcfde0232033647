"""Fallback: OMPL RRT-Connect in the joint box, validity = membership of the aspect A3.

Motion validation resolution: OMPL checks a motion at a fraction of the space's maximum
extent (the joint box diagonal). We set that fraction so the step is half a grid cell, a
little finer than the 0.7-cell spacing at which the grid screen checks the other planners'
segments, so RRT-Connect sees the same A3. OMPL's path simplifier shortcuts the result; the
exact certifier then re-checks it.

Seeds: OMPL draws every RNG's seed from one process-global generator, which
`RNG.setSeed` re-seeds (it logs an error once sampling has started, but the new seed
takes effect; measured with ompl 2.0.1). So each call re-seeds it with the query's seed and
builds its planner and simplifier afterwards, all under one process-wide lock: the same
query with the same seed gives the same path, whichever thread asks. The simplifier runs to
convergence, not for a time budget, for the same reason.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator

import numpy as np

from planner.planners.base import Path, PathPlanner, SearchQuery

RANGE_DEG = 20.0
RETRIES = 2  # further attempts (new seeds) when a path fails certification
MIN_BUDGET_S = 0.005
_OMPL_LOCK = threading.Lock()  # OMPL's seed generator and log level are process-global


class RRTConnectPlanner(PathPlanner):
    name = "rrtconnect"
    failure_code = "TIMEOUT"
    failure_message = "RRT-Connect found no certified path in time"

    def solve(self, query: SearchQuery, deadline: float) -> Path | None:
        budget = deadline - time.perf_counter()
        if budget <= MIN_BUDGET_S:
            return None
        wp = rrt_connect(self.space, query.q0, query.qf, budget, query.seed)
        return None if wp is None else Path(wp, "rrtconnect")

    def alternatives(self, query: SearchQuery, deadline: float) -> Iterator[Path]:
        for k in range(1, RETRIES + 1):
            budget = deadline - time.perf_counter()
            if budget <= MIN_BUDGET_S:
                return
            wp = rrt_connect(self.space, query.q0, query.qf, budget, query.seed + k)
            if wp is None:
                return
            yield Path(wp, "rrtconnect")


def rrt_connect(space, q0: np.ndarray, qf: np.ndarray, timeout: float, seed: int) -> np.ndarray | None:
    """Waypoints (K, 3) of a simplified RRT-Connect path, or None on timeout."""
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    aspect, screen = space.aspect, space.screen
    lower, upper = aspect.lower, aspect.centre(np.array(aspect.shape) - 1)
    with _OMPL_LOCK:
        ou.setLogLevel(ou.LogLevel.LOG_NONE)  # silence the re-seeding message only
        ou.RNG.setSeed(int(seed) % 0x7FFFFFFF or 1)
        ou.setLogLevel(ou.LogLevel.LOG_WARN)
        state_space = ob.RealVectorStateSpace(3)
        bounds = ob.RealVectorBounds(3)
        for k in range(3):
            bounds.setLow(k, float(lower[k]))
            bounds.setHigh(k, float(upper[k]))
        state_space.setBounds(bounds)
        ss = og.SimpleSetup(state_space)

        def valid(state) -> bool:
            return screen.point_inside(state[0], state[1], state[2])

        ss.setStateValidityChecker(valid)
        si = ss.getSpaceInformation()
        si.setStateValidityCheckingResolution(0.5 * aspect.resolution / state_space.getMaximumExtent())
        start, goal = state_space.allocState(), state_space.allocState()
        for k in range(3):
            start[k] = float(q0[k])
            goal[k] = float(qf[k])
        ss.setStartAndGoalStates(start, goal)
        planner = og.RRTConnect(si)
        planner.setRange(math.radians(RANGE_DEG))
        ss.setPlanner(planner)
        try:
            status = ss.solve(float(timeout))
            if not ss.haveExactSolutionPath() or "Exact" not in str(status):
                return None
            ss.simplifySolution()
            path = ss.getSolutionPath()
            out = np.array([[path.getState(i)[k] for k in range(3)] for i in range(path.getStateCount())])
            del path
            return out
        finally:
            # Release the OMPL objects now (nanobind warns about any alive at exit). No cycle
            # holds them (the validity callback does not refer back), so reference counting
            # frees them at once; a gc.collect() here would walk the whole heap.
            del ss, planner, state_space, bounds, start, goal, si
