"""The time metric: resets near the grid's least-time bound, the corridor search for other
goals against an exact breadth-first search, and the synchronized execution of trial 3
within 5 % of the bound plus ramps (by the drive model the simulated device moves by)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.config import load_device
from drivers.sc040b import table_a3_limits
from motion.model import Motion
from motion.prediction import plan_execution
from planner.api import PlanRequest
from planner.aspect import NEIGHBOUR_OFFSETS
from planner.planners.base import linf_length
from planner.planners.gridsearch import GridSearch
from planner.planners.timefield import TimeField
from tests.conftest import TABLE1_DEG


@pytest.fixture(scope="module")
def bound_field(planner):
    """The plain 26-connected time field to Q_C: the bound resets are measured against."""
    return TimeField.load_or_build(planner.aspect, planner.checker.geometry, planner.home, corners=False)


@pytest.fixture(scope="module")
def search(planner):
    tf = planner.planners["timefield"]
    tf.warm_up()
    return tf._search


def test_resets_are_within_5_percent_of_the_grid_bound_and_repeatable(planner, aspect, checker, bound_field):
    starts = np.vstack([np.radians(TABLE1_DEG), aspect.sample_boundary(40, np.random.default_rng(9), checker=checker)])
    for q0 in starts:
        res = planner.plan(PlanRequest(q0, metric="time"))
        assert res.ok, (np.degrees(q0), res.error)
        bound = bound_field.bound_rad(q0)
        # The bound is in whole cells from q0's cell centre; q0 itself may sit up to half a
        # cell (per axis) nearer the goal.
        assert linf_length(res.waypoints) <= 1.05 * bound + aspect.resolution / 2, np.degrees(q0)
        again = planner.plan(PlanRequest(q0, metric="time"))
        assert np.array_equal(again.waypoints, res.waypoints)


def _exact_levels(aspect, goal: np.ndarray, starts: list[np.ndarray]) -> list[int]:
    """Least corner-free 26-connected steps from each start's cell to the goal's (BFS)."""
    field = TimeField(aspect, goal, corners=True)
    return [field.levels(q) for q in starts]


def test_corridor_search_paths_are_corner_free_grid_steps_near_the_least_time(planner, aspect, checker, search):
    pts = aspect.sample_boundary(8, np.random.default_rng(4), checker=checker)
    goals, starts = pts[:2], pts[2:]
    f = search.fine
    neighbour = {tuple(o) for o in NEIGHBOUR_OFFSETS}
    ratios = []
    for goal in goals:
        exact = _exact_levels(aspect, goal, list(starts))
        for q0, best in zip(starts, exact):
            cells = search.cell_path(q0, goal)
            assert cells is not None and best is not None
            idx = aspect.index_of(cells)
            steps = np.diff(idx, axis=0)
            assert all(tuple(s) in neighbour for s in steps)  # one 26-neighbour step at a time
            assert aspect.mask[tuple(idx.T)].all()  # every cell in A3
            for a, s in zip(idx[:-1], steps):  # no step cuts a corner
                for sub in np.ndindex(2, 2, 2):
                    corner = a + s * np.array(sub)
                    assert aspect.mask[tuple(corner)]
            ratios.append((len(cells) - 1) / max(best, 1))
    assert search.fallbacks == 0
    assert max(ratios) <= 1.10, ratios  # the PTP target; WEIGHT bounds the fine search to 1.05 inside the corridor
    assert f.lin(starts[0]) is not None


def test_whole_grid_search_is_within_its_weight_of_the_least_time(planner, aspect, checker, search):
    """The fallback (and the reference for the corridor): weighted A* on the whole grid."""
    pts = aspect.sample_boundary(5, np.random.default_rng(12), checker=checker)
    goal, starts = pts[0], list(pts[1:])
    exact = _exact_levels(aspect, goal, starts)
    fine, _, _, corridor, bdist, _, keys, nodes = search._state()
    for q0, best in zip(starts, exact):
        a, b = search.fine.lin(q0), search.fine.lin(goal)
        path = search._fine(a, b, fine, corridor, np.int32(0), bdist, 0, keys, nodes)
        assert len(path) - 1 <= math.floor(GridSearch.WEIGHT * best + 1e-9)


def test_ptp_with_the_time_metric_is_certified_and_repeatable(planner, aspect, checker):
    pts = aspect.sample_boundary(6, np.random.default_rng(21), checker=checker)
    for a, b in zip(pts[:3], pts[3:]):
        res = planner.plan(PlanRequest(a, b, metric="time"))
        assert res.ok, res.error
        assert res.certificate.ok
        again = planner.plan(PlanRequest(a, b, metric="time"))
        assert np.array_equal(again.waypoints, res.waypoints)


def test_synchronized_resets_take_at_most_5_percent_over_the_bound_plus_ramps(planner, bound_field):
    """The predicted curve is the one the simulated device traces (same drive model); its
    duration against the field's bound plus one v/a of ramps per segment, and (stricter: via
    points cost their ramps, so few of them) plus the ramps of one segment only. Trial 3's
    path once had 17 segments, 15 of them 1 deg long: 1.008x the first, 1.08x the second."""
    device = load_device()
    limits = table_a3_limits(device.motors)
    v = limits.joint_speed(device.motors.gear_ratio)
    a = limits.joint_accel(device.motors.gear_ratio)
    for point in TABLE1_DEG:
        q0 = np.radians(point)
        res = planner.plan(PlanRequest(q0, metric="time"))
        ex = plan_execution(
            q0, res.waypoints, "synchronized", limits, device.motors.gear_ratio, math.radians(0.5), Motion.of(device)
        )
        segments = len(res.waypoints) - 1
        target = bound_field.bound_rad(q0) / v + segments * v / a
        assert ex.t[-1] <= 1.05 * target, (point, ex.t[-1], target, segments)
        assert ex.t[-1] <= 1.05 * (bound_field.bound_rad(q0) / v + v / a), (point, ex.t[-1], segments)
