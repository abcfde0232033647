"""The one list of planner, metric and morphology names. No imports, so the wire schemas, the
command line and the planner registry all read it without loading the planner."""

from __future__ import annotations

# Concrete planners (each a PathPlanner in planner/planners/).
PATH_PLANNERS = ("direct", "heuristic", "rrtconnect", "geodesic", "timefield")
PLANNERS = ("auto", *PATH_PLANNERS)
METRICS = ("length", "time")
# What a returned path is called: the heuristic names its two shapes, the others their planner.
MORPHOLOGIES = ("direct", "cis", "trans", "rrtconnect", "geodesic", "timefield")
