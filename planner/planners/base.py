"""The one interface every planner answers (OMPL's `Planner::solve(ptc)`, MoveIt's pipeline).

A planner gets a `SearchQuery` and a deadline and returns a `Path` or None. It searches on the
aspect grid only; the pipeline in planner/api.py validates the request, chains planners
(auto is a configured list of them) and certifies whatever they propose. When the first
proposal fails certification, the pipeline asks `alternatives` for more, cheapest first;
it pulls them through `proposals`, which a planner whose alternatives share work with its
first path (a field descent) overrides to do that work once.
Planners hold no state that changes between calls, so one instance serves many threads.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from planner.aspect import Aspect
from planner.screen import GridScreen


def linf_length(wp: np.ndarray) -> float:
    """A joint path's L-inf length: the sum over segments of the largest joint travel, which
    at the joint speed limit is its motion time (ramps aside)."""
    d = np.diff(np.asarray(wp, dtype=float), axis=0)
    return float(np.abs(d).max(axis=1).sum()) if len(d) else 0.0


@dataclass(frozen=True)
class SearchQuery:
    q0: np.ndarray  # (3,) rad, a valid state of A3
    qf: np.ndarray  # (3,) rad, a valid state of A3
    metric: str = "length"  # length | time (schemas.names.METRICS)
    seed: int = 0  # for randomised planners: the same query and seed give the same path


@dataclass(frozen=True)
class Path:
    waypoints: np.ndarray  # (K, 3) rad, q0 first and qf last
    morphology: str  # schemas.names.MORPHOLOGIES


@dataclass(frozen=True)
class PlanningSpace:
    """What planners search in: the aspect grid and its screen (shared, read-only)."""

    aspect: Aspect
    screen: GridScreen
    home: np.ndarray
    geometry: object  # planner.geometry.Geometry (names the caches kept beside the aspect's)


class PathPlanner(ABC):
    """A planner: `solve` within a deadline (time.perf_counter() seconds) or give up."""

    name: ClassVar[str]
    # What the pipeline reports when this planner, asked alone, finds nothing certifiable.
    failure_code: ClassVar[str] = "NO_PATH"
    failure_message: ClassVar[str] = "no path"

    def __init__(self, space: PlanningSpace) -> None:
        self.space = space

    @abstractmethod
    def solve(self, query: SearchQuery, deadline: float) -> Path | None:
        """The planner's best path on the grid, or None."""

    def alternatives(self, query: SearchQuery, deadline: float) -> Iterator[Path]:
        """Further paths to try, best first, when `solve`'s path fails certification."""
        return iter(())

    def proposals(self, query: SearchQuery, deadline: float) -> Iterator[Path]:
        """`solve`'s path, then the alternatives, each computed only when it is pulled."""
        path = self.solve(query, deadline)
        if path is not None:
            yield path
            yield from self.alternatives(query, deadline)

    def warm_up(self) -> None:
        """Pay one-time costs (compilation, precomputed fields) before any deadline runs."""
        return None

    def precomputed_for(self, query: SearchQuery) -> bool:
        """Whether this query is answered from data already at hand (no field to build first):
        what an auto step with precomputed_only asks before running this planner."""
        return True
