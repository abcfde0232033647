"""Fallback: OMPL RRT-Connect in the joint box, validity = membership of the aspect A3.

Motion validation resolution: OMPL checks a motion at a fraction of the space's maximum
extent (the joint box diagonal). We set that fraction so the step is half a grid cell: the
same density the heuristic's grid screen uses, so both planners see the same A3; the exact
certifier then re-checks the result. Shortcutting and smoothing come from OMPL's simplifier.
"""

from __future__ import annotations

import math

import numpy as np

from planner.heuristic import GridScreen

_SEEDED: list[bool] = []  # mirrors OMPL's own process-global RNG state


def _quiet_ompl() -> None:
    from ompl import util as ou

    ou.setLogLevel(ou.LogLevel.LOG_WARN)


def rrt_connect(
    screen: GridScreen,
    lower: np.ndarray,
    upper: np.ndarray,
    q0: np.ndarray,
    qf: np.ndarray,
    timeout: float,
    seed: int | None = None,
) -> np.ndarray | None:
    """Waypoints (K, 3) of a simplified RRT-Connect path, or None on timeout."""
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    _quiet_ompl()
    if seed is not None and not _SEEDED:
        # OMPL's RNG is process-global and takes a seed only before its first use.
        ou.RNG.setSeed(int(seed) & 0x7FFFFFFF or 1)
        _SEEDED.append(True)
    space = ob.RealVectorStateSpace(3)
    bounds = ob.RealVectorBounds(3)
    for k in range(3):
        bounds.setLow(k, float(lower[k]))
        bounds.setHigh(k, float(upper[k]))
    space.setBounds(bounds)
    ss = og.SimpleSetup(space)

    def valid(state) -> bool:
        return screen.point_inside(state[0], state[1], state[2])

    ss.setStateValidityChecker(valid)
    si = ss.getSpaceInformation()
    extent = space.getMaximumExtent()
    si.setStateValidityCheckingResolution(0.5 * screen.aspect.resolution / extent)
    start, goal = space.allocState(), space.allocState()
    for k in range(3):
        start[k] = float(q0[k])
        goal[k] = float(qf[k])
    ss.setStartAndGoalStates(start, goal)
    planner = og.RRTConnect(si)
    planner.setRange(math.radians(20.0))
    ss.setPlanner(planner)
    try:
        status = ss.solve(float(timeout))
        if not ss.haveExactSolutionPath() or "Exact" not in str(status):
            return None
        ss.simplifySolution(max(0.01, min(0.2, timeout / 4)))
        path = ss.getSolutionPath()
        out = np.array([[path.getState(i)[k] for k in range(3)] for i in range(path.getStateCount())])
        del path
        return out
    finally:
        # Release the OMPL objects now (nanobind warns about any alive at exit). No cycle
        # holds them (the validity callback does not refer back), so reference counting
        # frees them at once; a gc.collect() here would cost ~65 ms on a large heap.
        del ss, planner, space, bounds, start, goal, si
