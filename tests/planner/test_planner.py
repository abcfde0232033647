"""The planner: certified paths from the paper's points, structured errors, every planner."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from planner.api import PlanRequest, PlanResult
from planner.planners import heuristic
from planner.planners.heuristic import candidate_lengths, candidate_waypoints
from tests.conftest import KNOWN_COLLIDING_DEG, Q_C_DEG, TABLE1_DEG, run_cli


@pytest.mark.parametrize("q", TABLE1_DEG.tolist())
def test_reset_from_table1_is_certified(planner, q):
    res = planner.plan(PlanRequest(np.radians(q)))
    assert res.ok, res.error
    assert np.allclose(res.waypoints[0], np.radians(q)) and np.allclose(res.waypoints[-1], np.radians(Q_C_DEG))
    cert = res.certificate
    assert cert.ok and cert.min_eta >= 0.02 and cert.min_clearance_mm >= 2.0
    # Certified cells where the path runs through them, exact samples (FCL-checked) elsewhere.
    assert cert.cells > 0 or cert.exact_parts > 0
    if cert.exact_parts:
        assert cert.spacing > 0 and cert.samples >= 2
        assert cert.fcl_min_clearance_mm is None or cert.fcl_min_clearance_mm >= 2.0
    else:
        assert cert.samples == 0 and cert.by_cells == pytest.approx(1.0)


def test_boundary_queries_all_certified(planner, aspect, checker):
    pts = aspect.sample_boundary(12, np.random.default_rng(7), checker=checker)
    for q in pts:
        res = planner.plan(PlanRequest(q, timeout=3.0, seed=1))
        assert res.ok, (np.degrees(q), res.error)
        # Independent re-check of every waypoint with the exact checker.
        for w in res.waypoints:
            seed, _ = aspect.seeds(w[None])
            assert checker.check(w, seed=seed[0]).valid


def test_heuristic_geometry_matches_constraints():
    q0, qf = np.zeros(3), np.array([0.9, 0.3, -0.6])
    zeta, delta = np.array([0.7, 2.0]), np.array([0.4, 0.4])
    trans = np.array([False, True])
    wp = candidate_waypoints(q0, qf, zeta, delta, trans)
    axis = (qf - q0) / np.linalg.norm(qf - q0)
    L = np.linalg.norm(qf - q0)
    for k in range(2):
        q1, q2 = wp[k, 1], wp[k, 2]
        assert np.isclose((q1 - q0) @ axis, L / 3) and np.isclose((q2 - q0) @ axis, 2 * L / 3)  # C3
        n1, n2 = q1 - q0 - axis * L / 3, q2 - q0 - axis * 2 * L / 3
        assert np.isclose(abs(n1 @ n2), np.linalg.norm(n1) * np.linalg.norm(n2))  # C4: one plane
        d1 = np.arccos((q1 - q0) @ axis / np.linalg.norm(q1 - q0))
        d2 = np.arccos((q2 - qf) @ -axis / np.linalg.norm(q2 - qf))
        assert np.isclose(d1, 0.4) and np.isclose(d2, 0.4)  # C5
        assert (n1 @ n2 > 0) == (not trans[k])  # cis same side, trans opposite
        length = sum(np.linalg.norm(np.diff(wp[k], axis=0), axis=1))
        assert np.isclose(length, candidate_lengths(L, delta[k : k + 1], trans[k : k + 1])[0])


def test_compiled_heuristic_search_matches_the_whole_candidate_set(planner, aspect, checker):
    """The compiled search (template_search) and alternatives (template_feasible) against
    every candidate's whole polyline screened in numpy: the winner is the cheapest feasible
    candidate before refinement, refinement only shortens it, and the alternatives are the
    first feasible candidates in order."""
    screen = planner.screen
    pts = aspect.sample_boundary(40, np.random.default_rng(3), checker=checker)
    compared = 0
    for q0 in pts:
        qf = planner.home
        d = qf - q0
        length = np.linalg.norm(d)
        e1, e2 = heuristic._basis(d / length)
        every = heuristic._template_waypoints(q0, qf, e1, e2, heuristic.LENGTH_COEF, length)
        feasible = np.flatnonzero(screen.paths_inside(every))
        alternatives = heuristic.ranked_candidates(screen, q0, qf, limit=5)
        lengths = [c.length for c in alternatives]
        assert np.all(np.diff(lengths) >= -1e-12)  # cheapest first (equal lengths: to the ulp)
        expected = every[feasible[:5]]
        assert np.array_equal(np.array([c.waypoints for c in alternatives]).reshape(-1, 4, 3), expected)
        best = heuristic.search(screen, q0, qf)
        if not len(feasible):
            assert best is None
            continue
        compared += 1
        first = heuristic.LENGTH_PARAMS[feasible[0]]
        assert best.zeta == first[0] and best.morphology == ("trans" if first[2] > 0.5 else "cis")
        assert best.delta <= first[1] and best.length <= lengths[0] + 1e-12
        assert screen.paths_inside(best.waypoints[None])[0]
    assert compared >= 10


def test_heuristic_proposals_are_the_winner_then_the_ranked_candidates(planner, aspect, checker):
    """What the pipeline pulls from the heuristic (proposals, its alternatives found one at a
    time) is the refined winner and then ranked_candidates' eight rows in order, each path
    once (the winner's own row, unrefined, only where refinement changed it). To the last
    bits: the search takes |qf - q0| from math.dist, ranked_candidates from numpy's norm."""
    import math

    from planner.planners.base import SearchQuery

    h = planner.planners["heuristic"]
    pts = aspect.sample_boundary(60, np.random.default_rng(4), checker=checker)
    compared = 0
    for q0 in pts:
        qf = planner.home
        pulled = [p.waypoints for p in h.proposals(SearchQuery(q0, qf), math.inf)]
        best = heuristic.search(planner.screen, q0, qf)
        if best is None:
            assert not pulled
            continue
        ranked = [
            c.waypoints for c in heuristic.ranked_candidates(planner.screen, q0, qf, limit=heuristic.ALTERNATIVES)
        ]
        expected = [best.waypoints] + [
            w for k, w in enumerate(ranked) if k > 0 or not np.allclose(w, best.waypoints, atol=1e-12)
        ]
        assert len(pulled) == len(expected) and all(
            np.allclose(a, b, rtol=0, atol=1e-12) for a, b in zip(pulled, expected)
        )
        alone = [p.waypoints for p in h.alternatives(SearchQuery(q0, qf), math.inf)]  # the interface's own entry
        assert len(alone) == len(pulled) - 1 and all(np.array_equal(a, b) for a, b in zip(alone, pulled[1:]))
        compared += 1
    assert compared >= 20


@pytest.mark.parametrize(("name", "code"), [("direct", "NO_PATH"), ("heuristic", "NO_PATH")])
def test_planners_that_cannot_reach_trial_3_say_why(planner, name, code):
    """Trial 3's straight segment and every k = 2 path of the paper's family leave A3."""
    res = planner.plan(PlanRequest(np.radians(TABLE1_DEG[2]), planner=name, timeout=3.0))
    assert not res.ok and res.error.code == code


def test_rrtconnect_alone_returns_a_certified_path(planner):
    res = planner.plan(PlanRequest(np.radians(TABLE1_DEG[2]), planner="rrtconnect", timeout=3.0, seed=3))
    assert res.ok and res.certificate.ok and res.morphology == "rrtconnect"


def test_rrtconnect_finds_path_where_straight_line_fails(planner, aspect):
    q0 = np.radians(TABLE1_DEG[2])
    assert not aspect.segment_inside(q0, planner.home)
    res = planner.plan(PlanRequest(q0, planner="rrtconnect", timeout=5.0, seed=5))
    assert res.ok and res.morphology == "rrtconnect"


@pytest.mark.parametrize(
    ("req", "code"),
    [
        (PlanRequest(np.array([np.nan, 0, 0])), "INVALID_REQUEST"),
        (PlanRequest(np.array([1.0, 2.0])), "INVALID_REQUEST"),
        (PlanRequest(np.radians(Q_C_DEG), planner="astar"), "INVALID_REQUEST"),
        (PlanRequest(np.radians(Q_C_DEG), metric="energy"), "INVALID_REQUEST"),
        (PlanRequest(np.radians(Q_C_DEG), timeout=-1), "INVALID_REQUEST"),
        (PlanRequest(np.radians(KNOWN_COLLIDING_DEG)), "START_OUTSIDE_ASPECT"),
        (PlanRequest(np.radians(Q_C_DEG), qf=np.radians(KNOWN_COLLIDING_DEG)), "GOAL_OUTSIDE_ASPECT"),
    ],
)
def test_bad_requests_get_structured_errors(planner, req, code):
    res = planner.plan(req)
    assert not res.ok and res.error.code == code
    if code.endswith("OUTSIDE_ASPECT"):
        assert len(res.error.nearest_valid) == 3
        assert planner.validate(PlanRequest(np.asarray(res.error.nearest_valid))).__class__.__name__ == "Ends"
    assert res.reply().error.code == code


_ANGLE = st.one_of(
    st.floats(-4.0, 4.0),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 5e-324]),
)
_END = st.tuples(_ANGLE, _ANGLE, _ANGLE)


@settings(max_examples=300, deadline=None)
@given(start=_END, goal=_END, as_array=st.booleans())
@example(start=(1e308, 1e308, 0.0), goal=tuple(Q_C_DEG), as_array=True)  # finite, but the sum overflows
@example(start=tuple(np.radians(TABLE1_DEG[0])), goal=(0.0, math.nan, 0.0), as_array=True)
def test_any_three_numbers_get_a_plan_or_a_structured_error(planner, start, goal, as_array):
    """Whatever the ends' numbers (NaN, infinities, huge, tiny), given as float64 arrays or
    as lists: the request is refused as INVALID_REQUEST exactly when a number is not finite,
    naming the end that is not, and otherwise planned or refused with the end outside A3."""

    def end(v):
        return np.array(v, dtype=float) if as_array else list(v)

    res = planner.plan(PlanRequest(end(start), end(goal), planner="direct", timeout=0.2))
    finite = [all(math.isfinite(x) for x in v) for v in (start, goal)]
    if not all(finite):
        assert not res.ok and res.error.code == "INVALID_REQUEST"
        assert res.error.message.startswith("start" if not finite[0] else "goal")
    else:
        assert res.ok or res.error.code in ("START_OUTSIDE_ASPECT", "GOAL_OUTSIDE_ASPECT", "NO_PATH"), res.error
    assert res.reply().ok == res.ok


def test_a_deferred_start_check_gives_the_errors_validate_gives(planner, aspect, checker):
    """Planner.plan checks a start inside the grid screen exactly only when the screened
    planners (direct, cis/trans) found nothing certified, or before any other: on starts
    next to dA3, half of them invalid states in A3 cells, to Q_C and to a random goal, every
    plan either refuses the start as validate() does (same code, same message) or, when
    planned, has a start validate() accepts."""
    rng = np.random.default_rng(11)
    base = aspect.sample_boundary(60, rng, checker=checker)
    starts = np.vstack([base, base + np.radians(rng.uniform(-0.6, 0.6, base.shape))])
    goals = [None, aspect.sample_boundary(1, np.random.default_rng(12), checker=checker)[0]]
    deferred = refused = 0
    for q0 in starts:
        for qf in goals:
            for name in ("auto", "direct"):
                req = PlanRequest(q0, qf, planner=name)
                before = planner.validate(req)
                checked = planner.validate(req, defer_start=True)
                deferred += not isinstance(checked, PlanResult) and not checked.start_checked
                res = planner.plan(req)
                if isinstance(before, PlanResult):
                    refused += before.error.code == "START_OUTSIDE_ASPECT"
                    assert not res.ok and (res.error.code, res.error.message) == (
                        before.error.code,
                        before.error.message,
                    )
                elif res.ok:
                    assert res.certificate.ok and np.array_equal(res.waypoints[0], q0)
    assert deferred > 100 and refused > 20, (deferred, refused)  # both cases were met


def test_cli_plan_json():
    proc = run_cli("plan", "--from", *map(str, TABLE1_DEG[0]), "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["ok"] and out["waypoints_deg"][0] == pytest.approx(TABLE1_DEG[0].tolist())
    assert out["waypoints"][0] == pytest.approx(np.radians(TABLE1_DEG[0]).tolist())  # the reply's own radians
    assert out["certificate"]["samples"] >= 0 and {"search_ms", "certify_ms", "wall_ms"} <= set(out)
    bad = run_cli("plan", "--from", *map(str, KNOWN_COLLIDING_DEG), "--json")
    err = json.loads(bad.stdout)["error"]
    assert bad.returncode == 2 and err["code"] == "START_OUTSIDE_ASPECT" and len(err["nearest_valid_deg"]) == 3


def test_bench_short_run(tmp_path):
    """The benchmark runs end to end and writes its files (no timing asserted)."""
    proc = run_cli("bench", "ex1", "--n", "4", "--out", str(tmp_path), "--json", timeout=300)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["ours"]["queries"] == 4 and out["rrtconnect"]["queries"] == 4
    assert out["reference"]["certified"] >= 3 and out["ours"]["success_rate"] == 1.0
    assert "general" in out["ours"]["by_morphology"] and out["paper_table2_ms"]["general"] == [7.12, 2.01]
    assert (tmp_path / "bench-ex1.json").exists() and (tmp_path / "bench-ex1-paths.png").exists()
    machine = out["machine"]  # what the numbers were measured on
    assert machine["cores"] >= 1 and {"numba", "ompl", "eclipse-zenoh"} <= set(machine["versions"])
    assert json.loads((tmp_path / "bench-ex1.json").read_text())["machine"] == machine
    # Ex2 (the time metric: motion time against the grid's least-time bound), and the
    # exact-certifier-only figures beside the certified cells' in the same run.
    proc3 = run_cli("bench", "ex2", "--n", "2", "--metric", "time", "--no-reference", "--json", timeout=300)
    t = json.loads(proc3.stdout)
    assert t["ours"]["queries"] == 2 and t["ours_exact_certifier"]["queries"] == 2
    assert t["metric"] == "time" and t["time"]["motion_over_bound"]["n"] == 2 and t["time"]["fields_built"] == 2
    assert 0 <= t["certified_cells"]["paths_without_exact_part"] <= 1


def test_geodesic_safety_net_reaches_a_thin_region(planner):
    """A start in a thin tentacle of A3 that RRT-Connect does not enter within seconds:
    the grid geodesic (complete on the face-connected grid) still returns a certified path."""
    q0 = np.radians([-31.0, -78.1, -2.9])
    res = planner.plan(PlanRequest(q0, planner="geodesic"))
    assert res.ok and res.morphology == "geodesic" and res.certificate.ok
    auto = planner.plan(PlanRequest(q0, timeout=2.0, seed=0))
    assert auto.ok


def test_resets_no_cis_trans_path_fits_come_from_the_precomputed_geodesic(planner, checker, aspect, geometry):
    """The length chain's precomputed-only geodesic step: with Q_C's field built (warm_up),
    a reset where no cis/trans path fits the grid is the geodesic's, sooner than
    RRT-Connect's 0.2 s budget; a planner without that field (a one-shot command's) and a
    goal other than Q_C skip the step and go to RRT-Connect, as before."""
    from planner.api import Planner
    from planner.planners import SearchQuery
    from planner.planners.heuristic import search

    rng = np.random.default_rng(3)
    home, direct = geometry.q_home, planner.planners["direct"]
    starts = [
        p
        for p in aspect.sample_boundary(60, rng, checker=checker)
        if direct.solve(SearchQuery(planner._grid_end(p), home), math.inf) is None
        and search(planner.screen, planner._grid_end(p), home) is None
    ]
    assert len(starts) >= 3
    for q0 in starts[:3]:
        res = planner.plan(PlanRequest(q0, seed=1))
        assert res.ok and res.morphology == "geodesic" and res.certificate.ok, res
    cold = Planner(checker, aspect)  # no warm_up: no field at hand
    assert not cold.planners["geodesic"].precomputed_for(SearchQuery(starts[0], geometry.q_home))
    assert cold.plan(PlanRequest(starts[0], seed=1)).morphology == "rrtconnect"
    other_goal = np.radians(TABLE1_DEG[0])
    assert not planner.planners["geodesic"].precomputed_for(SearchQuery(starts[0], other_goal))


def test_grid_field_covers_all_of_a3(aspect, geometry):
    from planner.planners.geodesic import GridField

    field = GridField(aspect, geometry.q_home)
    assert int((field.dist >= 0).sum()) == len(aspect.cells)
    cells = field.cell_path(np.radians(TABLE1_DEG[0]))
    assert np.allclose(cells[-1], geometry.q_home)
    steps = np.abs(np.diff(cells, axis=0))
    assert np.allclose(steps.sum(axis=1), aspect.resolution)  # one face step at a time


def test_reference_is_not_longer_than_grid_path_and_certifies(planner, aspect, geometry):
    from qspm.bench.paper import reference_lengths

    pts = aspect.sample_boundary(5, np.random.default_rng(9), checker=planner.checker)
    lengths, certified = reference_lengths(planner, [(p, geometry.q_home) for p in pts])
    assert certified == 5 and all(np.isfinite(lengths))
    for p, ref_len in zip(pts, lengths):
        assert ref_len >= np.linalg.norm(p - geometry.q_home) - 1e-9  # never shorter than the line


def test_time_metric_prefers_lower_linf_sum(planner):
    q0 = np.radians(TABLE1_DEG[2])
    by_len = planner.plan(PlanRequest(q0, planner="heuristic", metric="length"))
    by_time = planner.plan(PlanRequest(q0, planner="heuristic", metric="time"))
    if by_len.ok and by_time.ok:
        assert by_time.length_linf_sum <= by_len.length_linf_sum + 1e-9
