"""The one list of planner, metric and morphology names and the plan timeout's limit. No
imports: the wire schemas, the command line and the planner registry all read it, and the
planner depends on the schemas package, never the other way round."""

from __future__ import annotations

# Concrete planners (each a PathPlanner in planner/planners/).
PATH_PLANNERS = ("direct", "heuristic", "rrtconnect", "geodesic", "timefield")
PLANNERS = ("auto", *PATH_PLANNERS)
METRICS = ("length", "time")
# What a returned path is called: the heuristic names its two shapes, the others their planner.
MORPHOLOGIES = ("direct", "cis", "trans", "rrtconnect", "geodesic", "timefield")
MAX_PLAN_TIMEOUT_S = 60.0  # the longest a plan request may ask for
