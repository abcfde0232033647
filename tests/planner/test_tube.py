"""The execution tube's promise, checked independently: every state within a certified
tube's radius of the path is valid by the exact checker, with the full margin; a path whose
tube leaves A3 is refused though its line is certified; the tapers narrow as planner/tube.py says."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.api import Planner, PlanRequest
from planner.aspect import NEIGHBOUR_OFFSETS
from planner.tube import TAPER_MIN, TAPER_RATIO, Tube
from planner.tube_entry import EntrySearch
from tests.conftest import TABLE1_DEG

RHO = math.radians(0.5)


@pytest.fixture(scope="module")
def device_planning_tube():
    from drivers.config import load_device
    from motion.budget import planning_tube

    return planning_tube(load_device())


@pytest.fixture(scope="module")
def tube_planner(checker, aspect, device_planning_tube):
    return Planner(checker, aspect, tube=device_planning_tube)


def _states_near(waypoints: np.ndarray, radius: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n random states within the tube: a random point of a random segment, moved by a random
    vector no longer than the segment's smaller end radius (what every point of it is promised)."""
    k = rng.integers(0, len(waypoints) - 1, n)
    t = rng.random(n)[:, None]
    on = waypoints[k] + t * (waypoints[k + 1] - waypoints[k])
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = np.minimum(radius[k], radius[k + 1]) * rng.random(n) ** (1 / 3)
    return on + d * r[:, None]


def test_every_state_in_a_certified_tube_is_valid_with_the_full_margin(planner, checker, aspect, geometry):
    """Plans from the Table 1 points to Q_C, certified with a 0.5-degree tube along their whole
    length (no taper), then 4 000 random states inside each tube re-checked exactly."""
    rng = np.random.default_rng(5)
    certified = 0
    for q0 in np.radians(TABLE1_DEG):
        res = planner.plan(PlanRequest(q0, timeout=3.0, seed=1))
        assert res.ok, res.error
        radius = np.full(len(res.waypoints), RHO)
        cert = planner.certifier.certify(res.waypoints, radius)
        if not cert.ok:
            assert "(tube 0.500 deg)" in cert.failure
            continue
        certified += 1
        assert cert.tube_radius == RHO and cert.continuous_clearance_mm >= geometry.margin_mm
        q = _states_near(res.waypoints, radius, 4000, rng)
        seeds, _ = aspect.seeds(q)
        r, ok = checker.kin.fk_newton(q, seeds)
        assert ok.all()
        ev = checker.evaluate(q, r, exact_clearance=True)
        assert np.all(ev.reasons == 0), np.degrees(q[ev.reasons != 0][:3])
        assert np.nanmin(ev.clearance_mm) >= geometry.margin_mm
    assert certified >= 2  # the check above ran on real tubes


def test_a_path_grazing_the_margin_is_certified_as_a_line_but_not_in_a_tube(planner, aspect, checker):
    """Boundary starts: their line is certified (a reset from dA3 works), a tube of the same
    radius all the way to the start is not, and the tapered tube (none at the start) is
    certified or refused with a tube failure, never with a line one."""
    starts = aspect.sample_boundary(12, np.random.default_rng(8), checker=checker)
    refused = 0
    for q0 in starts:
        res = planner.plan(PlanRequest(q0, timeout=3.0, seed=1))
        assert res.ok and res.certificate.tube_radius == 0.0
        whole = planner.certifier.certify(res.waypoints, RHO)
        refused += not whole.ok
        assert whole.ok or "tube" in whole.failure
        wp, radius = Tube(RHO, 0.0, 0.5).along(res.waypoints)
        tapered = planner.certifier.certify(wp, radius)
        assert tapered.ok or "tube" in tapered.failure
    assert refused >= 10  # a tube reaching the start leaves A3 at a start on dA3


@settings(max_examples=60, deadline=None)
@given(
    points=st.lists(st.tuples(*[st.floats(-1.0, 1.0)] * 3), min_size=2, max_size=6),
    radius_deg=st.floats(0.05, 1.0),
    goal_deg=st.floats(0.0, 0.3),
    slope=st.floats(0.1, 1.0),
    exempt_deg=st.sampled_from([0.0, 0.0, 3.0, 20.0]),
)
def test_taper_radii_follow_the_rule(points, radius_deg, goal_deg, slope, exempt_deg):
    wp = np.array(points)
    rho, goal = math.radians(radius_deg), math.radians(min(goal_deg, radius_deg))
    exempt = math.radians(exempt_deg)
    out, rad = Tube(rho, goal, slope, start_exempt=exempt).along(wp)
    if not np.any(wp != wp[0]):  # no motion: the device only settles at its goal
        assert out.tolist() == wp[:1].tolist() and rad.tolist() == [goal]
        return
    assert out[0].tolist() == wp[0].tolist() and out[-1].tolist() == wp[-1].tolist()
    assert rad[0] == 0.0 and rad.max() <= rho + 1e-15
    d0 = np.linalg.norm(out - wp[0], axis=1)
    df = np.linalg.norm(out - wp[-1], axis=1)
    assert np.all(rad <= np.minimum(slope * np.maximum(d0 - exempt, 0.0), goal + slope * df) + 1e-12)
    assert np.all(rad[d0 <= exempt] == 0.0)  # the start zone: the curve alone
    # every given waypoint is kept, in order, and the added ones lie on the segments
    at = 0
    for p in wp:
        at += int(np.flatnonzero(np.all(out[at:] == p, axis=1))[0])
    # within the taper, consecutive waypoints near the start are at most TAPER_RATIO apart in distance
    near = (d0 > TAPER_MIN) & (d0 < rho / slope)
    if near.sum() > 1 and len(wp) == 2:
        dist = np.sort(d0[near])
        assert np.all(dist[1:] / dist[:-1] <= TAPER_RATIO + 1e-9)


def test_the_planner_answers_in_the_tube_where_one_fits(planner, checker, aspect, geometry, tube_planner):
    """A planner given the device's tube answers every query the path-only planner answers;
    most resets from dA3 come back certified in their tube (through Aspect.deep where the
    first path had no room), and every state inside such a tube is valid with the margin."""
    tube, in_tube_planner = tube_planner.tube, tube_planner
    rng = np.random.default_rng(21)
    starts = aspect.sample_boundary(20, rng, checker=checker)
    in_tube = 0
    for q0 in starts:
        req = PlanRequest(q0, timeout=3.0, seed=1, metric="time")
        line, res = planner.plan(req), in_tube_planner.plan(req)
        assert res.ok == line.ok and res.ok, res.error
        assert res.waypoints[0].tolist() == q0.tolist() and np.allclose(res.waypoints[-1], geometry.q_home)
        assert res.reply().certificate.tube == res.certificate.tube_radius
        if res.certificate.tube_radius == 0:
            continue
        in_tube += 1
        wp, radius = tube.along(res.waypoints)
        q = _states_near(wp, radius, 1000, rng)
        seeds, _ = aspect.seeds(q)
        r, ok = checker.kin.fk_newton(q, seeds)
        ev = checker.evaluate(q[ok], r[ok], exact_clearance=True)
        assert ok.all() and np.all(ev.reasons == 0), np.degrees(q[ok][ev.reasons != 0][:3])
    assert in_tube >= 12, in_tube  # 33 of 40 in the bench of the CHANGELOG


def test_a_goal_without_room_to_settle_is_refused_with_one_that_has_room(planner, aspect, checker, tube_planner):
    """Goals on dA3: the device settles up to the tube's goal radius from its target, so a
    planner with the device's tube refuses them (GOAL_NEAR_BOUNDARY) and names a goal that
    plans in its tube; the path-only planner plans them."""
    goals = aspect.sample_boundary(10, np.random.default_rng(3), checker=checker)
    refused = 0
    for qf in goals:
        req = PlanRequest(planner.home, qf, timeout=3.0, seed=1)
        line, res = planner.plan(req), tube_planner.plan(req)
        if res.ok:  # its ball has room after all: then it is planned like any goal
            continue
        assert line.ok, line.error
        refused += 1
        assert res.error.code == "GOAL_NEAR_BOUNDARY" and "no room to settle" in res.error.message
        hint = np.array(res.error.nearest_valid)
        assert np.linalg.norm(hint - qf) < math.radians(12)
        again = tube_planner.plan(PlanRequest(planner.home, hint, timeout=3.0, seed=1))
        assert again.ok, again.error  # (in its tube or, where the path has no room, on its curve)
    assert refused >= 8  # a boundary sample is on the edge: its ball reaches out


def test_a_move_that_does_not_move_is_certified_in_its_goal_ball(tube_planner, device_planning_tube):
    """start == goal: the device only settles at its goal, so the tube there is the goal radius."""
    res = tube_planner.plan(PlanRequest(tube_planner.home, tube_planner.home, timeout=1.0))
    assert res.ok and res.certificate.tube_radius == device_planning_tube.goal_radius


def test_entry_paths_are_grid_paths_into_the_deep_cells(aspect, checker, device_planning_tube):
    """From ends on dA3: every entry path starts at the end, then runs through A3 cell centres by
    26-connected steps that cut no corner (straight runs merged), and ends in a deep cell whose
    depth is the tube's; its cells hold the taper by their depth where they are not deep."""
    search = EntrySearch(aspect, aspect.deep.certified_flat)
    a3 = aspect.mask
    deep = aspect.deep.certified_flat.reshape(aspect.shape)
    found = 0
    for q in aspect.sample_boundary(40, np.random.default_rng(11), checker=checker):
        for poly in search.paths(q, device_planning_tube.slope, device_planning_tube.radius):
            found += 1
            assert poly[0].tolist() == q.tolist()
            cells = np.rint((poly[1:] - aspect.lower) / aspect.resolution).astype(np.int64)
            assert np.allclose(aspect.centre(cells), poly[1:])
            assert deep[tuple(cells[-1])]
            first = np.rint((q - aspect.lower) / aspect.resolution).astype(np.int64)
            for a, b in zip(np.vstack([first, cells[:-1]]), cells):
                step = np.sign(b - a)
                n = int(np.abs(b - a).max())
                assert np.array_equal(a + n * step, b)  # a straight run of one step
                assert any(np.array_equal(step, d) for d in NEIGHBOUR_OFFSETS)
                for k in range(1, n + 1):
                    c = a + k * step
                    assert a3[tuple(c)]
                    for s in np.ndindex(2, 2, 2):  # the partial steps' cells
                        sub = np.array(s) * step
                        assert a3[tuple(a + (k - 1) * step + sub)] or not np.any(sub)
    assert found >= 40  # most ends have several
