"""`in_aspect` means what a user expects: every state of every returned path is in A3, and a
plan (a reset) from any of them is accepted."""

from __future__ import annotations

import numpy as np
import pytest

from planner.api import PlanRequest

pytestmark = pytest.mark.timeout(300)


def _densify(wp: np.ndarray, step: float) -> np.ndarray:
    pts = [wp[0]]
    for a, b in zip(wp[:-1], wp[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        pts += [a + (b - a) * k / n for k in range(1, n + 1)]
    return np.array(pts)


def test_every_state_of_returned_paths_is_in_a3_and_plans_from_there(planner, aspect, checker):
    rng = np.random.default_rng(5)
    pts = aspect.sample_boundary(40, rng, checker=checker)
    pairs = [(pts[i], pts[(i * 7 + 3) % len(pts)]) for i in range(len(pts))]
    on_paths, morphologies = [], set()
    for a, b in pairs:
        res = planner.plan(PlanRequest(a, b, timeout=5.0))
        assert res.ok, res.error
        morphologies.add(res.morphology)
        dense = _densify(res.waypoints, np.radians(0.25))
        assert aspect.touches(dense).all(), res.morphology
        on_paths.append(dense[rng.integers(len(dense))])
    # Paths outside the direct/cis/trans family are among those checked (RRT-Connect's or the
    # geodesic's: which one answers depends on auto's time budget for RRT-Connect).
    assert morphologies & {"rrtconnect", "geodesic"}, morphologies
    for q in on_paths:
        assert checker.check(q, seed=aspect.seeds(q[None])[0][0]).valid
        res = planner.plan(PlanRequest(q, timeout=5.0))  # a reset from there
        assert res.ok, (np.degrees(q), res.error)


def test_a_state_next_to_a3_but_in_a_cell_the_grid_left_out_is_planned_from(planner, aspect, checker):
    """Such states exist on certified paths; they are valid and must be accepted."""
    rng = np.random.default_rng(6)
    found = None
    for _ in range(200):
        a, b = aspect.sample_boundary(2, rng, checker=checker)
        res = planner.plan(PlanRequest(a, b, timeout=5.0))
        if not res.ok:
            continue
        dense = _densify(res.waypoints, np.radians(0.25))
        outside = dense[~aspect.contains(dense)]
        for q in outside:
            if checker.check(q, seed=aspect.seeds(q[None])[0][0]).valid:
                found = q
                break
        if found is not None:
            break
    assert found is not None, "no certified path crossed a cell the grid left out"
    assert not aspect.contains(found[None])[0] and aspect.touches(found[None])[0]
    res = planner.plan(PlanRequest(found, timeout=5.0))
    assert res.ok, res.error
    assert np.array_equal(res.waypoints[0], found)
