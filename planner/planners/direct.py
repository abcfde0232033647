"""The direct planner: the straight joint-space segment q0 -> qf, if it stays in A3."""

from __future__ import annotations

import numpy as np

from planner.planners.base import Path, PathPlanner, SearchQuery


class DirectPlanner(PathPlanner):
    name = "direct"
    failure_message = "the straight segment leaves A3"

    def solve(self, query: SearchQuery, deadline: float) -> Path | None:
        wps = np.empty((1, 2, 3))  # (filled in place: np.vstack cost a third of this call)
        wps[0, 0], wps[0, 1] = query.q0, query.qf
        return Path(wps[0], "direct") if bool(self.space.screen.paths_inside(wps)[0]) else None
