"""Paired A/B of the plan path between two trees: run once per tree, alternating, with
PYTHONPATH pointing at the tree (`git worktree add /tmp/base REV`), e.g.

    for i in 1 2 3; do for t in /tmp/base $PWD; do
      PYTHONPATH=$t .venv/bin/python tools/plan_ab.py --reps 4 > ab-$(basename $t)-$i.json; done; done

Prints one JSON object: per query its median wall time over the repetitions, and its outcome
(waypoints to 1e-9 rad, morphology, certificate with spacing in rad, error code and message),
so two trees can be compared for the same plans and the same speed in one run.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from planner.api import Planner, PlanRequest
from planner.aspect import load_or_build
from planner.geometry import load_geometry
from planner.validity import ValidityChecker


def queries(planner: Planner, n: int = 40) -> list[tuple]:
    """Boundary points to Q_C (both metrics), point pairs, invalid ends, start = goal, and
    every named planner on a few: (start, goal, metric, planner)."""
    pts = planner.aspect.sample_boundary(n, np.random.default_rng(7), checker=planner.checker)
    home = planner.home
    qs = [(p, home, "length", "auto") for p in pts] + [(p, home, "time", "auto") for p in pts[: n // 2]]
    qs += [(pts[i], pts[(i * 7 + 3) % n], m, "auto") for i in range(n) for m in ("length", "time")]
    bad = [np.radians([0.0, 80.0, 0.0]), np.array([np.nan, 0, 0]), np.radians([-60.0, 10.0, -45.0])]
    qs += [(b, home, "length", "auto") for b in bad] + [(home, b, "length", "auto") for b in bad]
    qs += [(home, home, "length", "auto"), (pts[0], pts[0], "time", "auto")]
    for name in ("direct", "heuristic", "rrtconnect", "geodesic", "timefield"):
        qs += [(pts[k], home, "length", name) for k in range(5)]
    return qs


def outcome(res) -> dict:
    cert = None
    if res.certificate is not None:
        cert = res.certificate._asdict()
        if "spacing_deg" in cert:  # trees from before the certificate was in SI units
            cert["spacing"] = math.radians(cert.pop("spacing_deg"))
        if "tube" in cert:  # trees from before the radius had its own name
            cert["tube_radius"] = cert.pop("tube")
        for k in ("failure_at", "failure_at_deg"):
            cert.pop(k, None)
        cert = {k: round(v, 9) if isinstance(v, float) else v for k, v in sorted(cert.items())}
    return {
        "ok": res.ok,
        "waypoints": None if res.waypoints is None else np.round(res.waypoints, 9).tolist(),
        "morphology": res.morphology,
        "certificate": cert,
        "error": None if res.error is None else [res.error.code, res.error.message],
    }


def _device_tube():
    """The planning tube of the packaged device, from either tree (the module moved)."""
    from drivers.config import load_device

    try:
        from motion.budget import planning_tube
    except ImportError:  # a tree from before the motion package
        from services.execution_tube import planning_tube
    return planning_tube(load_device())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=4, help="repetitions of the query set (default 4)")
    ap.add_argument(
        "--tube", action="store_true", help="plan in the packaged device's execution tube, as the service does"
    )
    args = ap.parse_args()
    checker = ValidityChecker(load_geometry(None))
    aspect, _ = load_or_build(checker, None, False, None)
    planner = Planner(checker, aspect, tube=_device_tube() if args.tube else None)
    planner.warm_up()
    qs = queries(planner)
    walls: list[list[float]] = [[] for _ in qs]
    outcomes = []
    for r in range(max(1, args.reps)):
        for k, (a, b, metric, name) in enumerate(qs):
            t = time.perf_counter()
            res = planner.plan(PlanRequest(a, b, planner=name, metric=metric, timeout=2.0, seed=k))
            walls[k].append((time.perf_counter() - t) * 1e3)
            if r == 0:
                outcomes.append(outcome(res))
    print(json.dumps({"queries": len(qs), "wall_ms": [float(np.median(w)) for w in walls], "outcomes": outcomes}))


if __name__ == "__main__":
    main()
