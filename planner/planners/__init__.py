"""Planners behind one interface (`PathPlanner.solve(query, deadline) -> Path | None`).

The registry maps every name of schemas.names.PATH_PLANNERS to its class; `auto` is a
configured list of `AutoStep`s over these names, run in order by the pipeline (planner/api.py).
"""

from __future__ import annotations

from dataclasses import dataclass

from planner.planners.base import Path, PathPlanner, PlanningSpace, SearchQuery
from planner.planners.direct import DirectPlanner
from planner.planners.geodesic import GeodesicPlanner
from planner.planners.heuristic import PaperHeuristic
from planner.planners.rrt import RRTConnectPlanner
from planner.planners.timefield import TimeFieldPlanner
from schemas.names import PATH_PLANNERS

REGISTRY: dict[str, type[PathPlanner]] = {
    cls.name: cls for cls in (DirectPlanner, PaperHeuristic, RRTConnectPlanner, GeodesicPlanner, TimeFieldPlanner)
}
assert tuple(REGISTRY) == PATH_PLANNERS, "schemas.names.PATH_PLANNERS and the registry must agree"


@dataclass(frozen=True)
class AutoStep:
    """One planner of the auto chain, with an optional time budget of its own."""

    planner: str
    budget_s: float | None = None  # None: until the request's deadline
    precomputed_only: bool = False  # run only where the planner answers from precomputed data

    def __post_init__(self) -> None:
        if self.planner not in REGISTRY:
            raise ValueError(f"unknown planner {self.planner!r} in the auto chain; use one of {', '.join(REGISTRY)}")
        if self.budget_s is not None and not self.budget_s > 0:
            raise ValueError(f"auto step {self.planner}: budget_s must be > 0")


# Where no cis/trans path fits, the grid geodesic answers from its precomputed field to Q_C
# sooner than RRT-Connect and with a shorter path (qspm bench ex1); for other goals it would
# first build a field, so there RRT-Connect comes first. A query RRT-Connect has not solved in
# 0.2 s is in a thin part of A3, where the complete grid geodesic behind it answers sooner.
DEFAULT_AUTO = (
    AutoStep("direct"),
    AutoStep("heuristic"),
    AutoStep("geodesic", precomputed_only=True),
    AutoStep("rrtconnect", 0.2),
    AutoStep("geodesic"),
)
# With the time metric: the straight segment is the fastest path there is when it is free
# (its time is the L-inf distance itself); else the time field's descent for resets; the
# sampling planner and the geodesic stay behind it for other goals.
TIME_AUTO = (AutoStep("direct"), AutoStep("timefield"), AutoStep("rrtconnect", 0.2), AutoStep("geodesic"))
AUTO = {"length": DEFAULT_AUTO, "time": TIME_AUTO}

__all__ = [
    "AUTO",
    "DEFAULT_AUTO",
    "TIME_AUTO",
    "REGISTRY",
    "AutoStep",
    "Path",
    "PathPlanner",
    "PlanningSpace",
    "SearchQuery",
]
