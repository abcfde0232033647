"""The direct planner: the straight joint-space segment q0 -> qf, if it stays in A3."""

from __future__ import annotations

import numpy as np

from planner.planners.base import Path, PathPlanner, Query


class DirectPlanner(PathPlanner):
    name = "direct"
    failure_message = "the straight segment leaves A3"

    def solve(self, query: Query, deadline: float) -> Path | None:
        wp = np.vstack([query.q0, query.qf])
        return Path(wp, "direct") if bool(self.space.screen.paths_inside(wp[None])[0]) else None
