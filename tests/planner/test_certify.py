"""The certificate's promise, checked independently: dense numpy sampling of every certified
path never finds a state closer than margin/2, and paths through obstacles are refused."""

from __future__ import annotations

import math

import numpy as np
import pytest

from planner.api import PlanRequest
from tests.conftest import KNOWN_COLLIDING_DEG, Q_C_DEG, TABLE1_DEG


def _dense_recheck(checker, aspect, waypoints, step_deg=0.02):
    """Independent numpy re-check at a fixed fine step, with continuation from the start."""
    pts = [waypoints[:1]]
    for a, b in zip(waypoints[:-1], waypoints[1:]):
        n = max(1, int(np.ceil(np.degrees(np.linalg.norm(b - a)) / step_deg)))
        pts.append(a + (np.arange(1, n + 1)[:, None] / n) * (b - a))
    q = np.vstack(pts)
    seeds, _ = aspect.seeds(q)
    r, ok = checker.kin.fk_newton(q, seeds)
    assert ok.all()
    ev = checker.evaluate(q, r, exact_clearance=True)
    return ev


def test_certified_paths_keep_half_margin_everywhere(planner, checker, aspect, geometry):
    starts = np.vstack([np.radians(TABLE1_DEG), aspect.sample_boundary(6, np.random.default_rng(31), checker=checker)])
    for q0 in starts:
        res = planner.plan(PlanRequest(q0, timeout=3.0, seed=2))
        assert res.ok, res.error
        cert = res.certificate
        assert cert.continuous_clearance_mm >= geometry.margin_mm / 2
        ev = _dense_recheck(checker, aspect, res.waypoints)
        # Every densely sampled state is valid but for, at most, the margin itself: the
        # guarantee is clearance > margin/2 between certified samples.
        assert np.all((ev.reasons == 0) | (ev.reasons == 32))
        assert np.nanmin(ev.clearance_mm) >= geometry.margin_mm / 2
        assert ev.eta.min() >= geometry.eta_threshold


@pytest.mark.parametrize("step_deg", [0.5, 2.0])
def test_every_pair_approaches_no_faster_than_its_rate(planner, aspect, checker, step_deg):
    """The per-pair bound the certifier bisects on (bounds.pair_rate_coefficients): over
    20 000 random steps from A3 states (0.5 degrees, and the certifier's largest, 2), no
    checked pair's exact clearance changes by more than its rate times the step (the
    platform's part taken at the turn rate along the step, bounds.turn_rate, from the two
    ends' Jacobians, as the certifier takes it), and the platform turns by no more than that
    rate times the step. The one-for-all rate is never below a pair's."""
    from planner.bounds import (
        SIGMA_SAFETY,
        clearance_rate,
        moving_r_max,
        pair_joint_rate_coefficients,
        pair_rate_coefficients,
        turn_rate,
    )
    from planner.kernels.certify import _rot_angle

    rng = np.random.default_rng(11)
    coef = np.array(pair_rate_coefficients(checker.collision))
    assert np.all(coef.sum(axis=1) <= clearance_rate(moving_r_max(checker.collision), 0.0) + 1e-9)
    q = aspect.centre(np.stack(np.unravel_index(rng.choice(aspect.cells, 20_000), aspect.shape), axis=1))
    d = rng.normal(size=q.shape)
    h = np.radians(step_deg)
    d *= h / np.linalg.norm(d, axis=1, keepdims=True)
    kern = planner.certifier.kernels
    ends = []
    for x in (q, q + d):
        seeds, found = aspect.seeds(x)
        r, reasons, _, sigma, _, pairs = kern.evaluate(x, seeds, np.inf)
        ends.append((reasons, sigma, pairs, found, r, checker.kin.jacobian(x, r)))
    (ra, sa, pa, fa, rot_a, ja), (rb, sb, pb, fb, rot_b, jb) = ends
    ok = (ra == 0) & (rb == 0) & fa & fb  # both ends assembled and valid: the pair rows are exact
    assert ok.sum() > 10_000
    w = turn_rate(ja[ok], jb[ok], d[ok] / h, np.maximum(sa, sb)[ok])
    assert np.all(w <= SIGMA_SAFETY * np.maximum(sa, sb)[ok] + 1e-9)  # never above the sigma_max bound
    turned = np.array([_rot_angle(x, y) for x, y in zip(rot_a[ok], rot_b[ok])])
    assert np.all(turned <= w * h + 1e-9), (turned / (w * h)).max()
    m = np.maximum(1.0, w)
    rate = coef[None, :, 0] + coef[None, :, 1] * m[:, None]
    change = np.abs(pb[ok] - pa[ok])
    assert np.all(change <= rate * h + 1e-9), (change / (rate * h)).max(axis=0)
    # The certifier's own split (pair_joint_rate_coefficients): each proximal link by its own
    # joint's step, the platform part as above; never more than the rate above, and it holds.
    split = pair_joint_rate_coefficients(checker.collision)
    assert np.allclose(split[:, :3].sum(axis=1), coef[:, 0]) and np.allclose(split[:, 3], coef[:, 1])
    move = np.abs(d[ok]) @ split[:, :3].T + split[None, :, 3] * m[:, None] * h
    assert np.all(move <= rate * h + 1e-9)
    assert np.all(change <= move + 1e-9), (change / move).max(axis=0)


def test_a_proximal_link_turns_rigidly_about_its_base_axis(checker, aspect):
    """Why a proximal link's reach has no sigma_max(J) factor (bounds.solid_reach): every
    capsule point of proximal link i moves by at most its radius times the joint step
    |dq_i|, whatever the other joints and the platform do."""
    cm = checker.collision
    rng = np.random.default_rng(5)
    q = aspect.centre(np.stack(np.unravel_index(rng.choice(aspect.cells, 2_000), aspect.shape), axis=1))
    dq = rng.normal(scale=np.radians(3.0), size=q.shape)
    eye = np.broadcast_to(np.eye(3), (len(q), 3, 3))  # a proximal link does not depend on the platform
    before, after = cm.segments(q, eye), cm.segments(q + dq, eye)
    offset = checked = 0
    for solid in cm.solids:
        end = offset + (solid.n_segments if solid.kind == "arc" else 1)
        if solid.body.startswith("proximal_"):
            leg = "ABC".index(solid.body[-1])
            disp = np.linalg.norm(after[:, offset:end] - before[:, offset:end], axis=-1).max(axis=(1, 2))
            assert np.all(disp <= solid.r_max * np.abs(dq[:, leg]) + 1e-9)
            assert np.all(disp > 0.5 * solid.r_max * np.abs(dq[:, leg]) - 1e-9)  # it does turn with its joint
            checked += 1
        offset = end
    assert checked == 3


def test_path_through_a_collision_is_refused(planner):
    # A straight line from Q_C through a known colliding configuration and back out.
    hit = np.radians(KNOWN_COLLIDING_DEG)
    home = np.radians(Q_C_DEG)
    cert = planner.certifier.certify(np.vstack([home, hit]))
    assert not cert.ok
    assert cert.failure is not None and cert.failure_at is not None


def test_certificate_reports_what_was_checked(planner):
    res = planner.plan(PlanRequest(np.radians(TABLE1_DEG[0])))
    fast = res.certificate._asdict()
    exact = planner.certifier.certify_exact(res.waypoints)._asdict()  # the same path, every part sampled
    assert exact["samples"] >= 2 and 0 < exact["spacing"] <= math.radians(2.0) + 1e-9 and exact["by_cells"] == 0
    for d in (fast, exact):
        assert d["ok"] and d["min_clearance_mm"] >= 2.0 and d["min_eta"] >= 0.02
        assert d["fcl_min_clearance_mm"] is None or d["fcl_min_clearance_mm"] >= 2.0
        assert d["continuous_clearance_mm"] >= 1.0
    if fast["samples"] == 0:  # certified cells carried the whole path
        assert fast["by_cells"] == pytest.approx(1.0) and fast["cells"] > 0 and fast["exact_parts"] == 0


def test_fcl_is_asked_exactly_where_the_closest_pair_is_within_its_window(planner, aspect):
    """FCL re-checks the closest sample whenever a pair there is within margin +
    FCL_WINDOW_MM, and only then; both cases occur on paths from dA3 to Q_C."""
    from planner.certify import FCL_WINDOW_MM

    rng = np.random.default_rng(3)
    margin = planner.checker.geometry.margin_mm
    seen = set()
    for q0 in aspect.sample_boundary(40, rng, checker=planner.checker):
        cert = planner.certifier.certify_exact(np.vstack([q0, planner.home]))
        if not cert.ok:
            continue
        asked = cert.fcl_min_clearance_mm is not None
        assert asked == (cert.min_clearance_mm < margin + FCL_WINDOW_MM), cert
        assert not asked or cert.fcl_min_clearance_mm >= margin
        seen.add(asked)
    assert seen == {True, False}


def test_no_motion_and_tiny_steps_are_certified(planner, aspect):
    """A path of one state, a repeated waypoint and a step of 1e-5 rad are motions (or none)
    the certifier must pass at a valid state: a boundary sample that is exactly a cell
    centre was refused (the rotation step of equal, slightly non-orthonormal float32 seeds
    read 2e-4 rad), so a reset planned from there fell through to RRT-Connect."""
    q = np.radians([-52.0, 37.9, -53.9])  # on dA3, a cell centre
    assert planner.certifier.certify(np.vstack([q, q])).ok
    step = q + np.radians([-1.0, 0.0, 1.0])
    assert planner.certifier.certify(np.vstack([q, q, step])).ok
    assert planner.certifier.certify(np.vstack([q, q + 1e-5, step])).ok
    res = planner.plan(PlanRequest(q, q))
    assert res.ok and res.morphology == "direct", res.error
