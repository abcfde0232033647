"""Self-collision: the numpy model agrees with FCL; a known collision is found."""

from __future__ import annotations

import numpy as np
from hypothesis import example, given, settings
from hypothesis import strategies as st

from planner.collision import quats_z_to, segment_distance
from planner.rotations import quat_to_matrix
from tests.conftest import KNOWN_COLLIDING_DEG, Q_C_DEG, TABLE1_DEG


def _states(kin, geometry, n, seed):
    rng = np.random.default_rng(seed)
    poses = geometry.workspace_centre + rng.uniform(geometry.workspace_lower, geometry.workspace_upper, (n, 3))
    r = kin.platform_from_pose(poses)
    return kin.ik_platform(r)[:, 2], r


_UNIT = st.floats(-1.0, 1.0, allow_nan=False)


@settings(max_examples=300, deadline=None)
@example(0.0, 4.9145542478414426e-163, 0.25, 1.0)  # found by hypothesis: the squares underflowed
@example(5e-324, 5e-324, 1.0, 1.0)  # and denormal parts
@given(_UNIT, _UNIT, st.floats(0.05, 1.0), st.sampled_from([1.0, 1e-7, 0.0]))
def test_capsule_placement_turns_the_axis_onto_the_segment(x, y, z, squash):
    """quats_z_to (and the kernels' copy, held equal through FCL's distances below) takes
    e_z onto each direction, down to e_z's own opposite and directions next to it (the x
    and y parts squashed towards 0)."""
    d = np.array([x * squash, y * squash, z])
    for z in (d, -d):
        q = quats_z_to(z[None])[0]
        assert abs(np.linalg.norm(q) - 1.0) < 1e-12
        assert np.allclose(quat_to_matrix(q) @ [0.0, 0.0, 1.0], z / np.linalg.norm(z), atol=1e-12)


def test_numpy_model_agrees_with_fcl(checker, kin, geometry):
    q, r = _states(kin, geometry, 150, seed=5)
    cm = checker.collision
    numpy_pairs = cm.pair_distances(q, r)
    for k in range(len(q)):
        fcl_pairs = cm.fcl_pair_distances(q[k], r[k])
        assert np.allclose(fcl_pairs, numpy_pairs[k], atol=1e-6), k
    # Both colliding and free states were in the sample.
    mins = numpy_pairs.min(axis=1)
    assert (mins < 0).any() and (mins > geometry.margin_mm).any()


def test_fast_clearance_is_exact_below_cutoff_and_a_bound_above(checker, kin, geometry):
    q, r = _states(kin, geometry, 4000, seed=6)
    exact = checker.collision.clearance(q, r)
    fast = checker.collision.clearance(q, r, cutoff=10.0)
    near = exact < 10.0
    assert np.allclose(fast[near], exact[near])
    assert np.all(fast <= exact + 1e-9)
    assert np.all(fast[~near] >= 10.0 - 1e-9)


def test_known_collision_is_reported(checker):
    rep = checker.check(np.radians(KNOWN_COLLIDING_DEG))
    assert not rep.valid
    assert rep.reasons == ["self_collision"]
    assert rep.clearance_mm < -5
    assert "handle" in rep.closest_pair


def test_paper_points_are_collision_free(checker, geometry):
    for q in np.vstack([TABLE1_DEG, Q_C_DEG]):
        rep = checker.check(np.radians(q))
        assert rep.clearance_mm >= geometry.margin_mm


def test_segment_distance_simple_cases():
    z = np.zeros(3)
    ex, ey = np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    assert np.isclose(segment_distance(z, ex, z + [0, 0, 2], ey + [0, 0, 2]), 2.0)
    assert np.isclose(segment_distance(z, ex, ex * 3, ex * 4), 2.0)  # collinear, apart
    assert np.isclose(segment_distance(z, ex, ey * 0.5 + ex * 0.5, ey * 2 + ex * 0.5), 0.5)


def test_the_kernels_capsule_rows_agree_with_fcl_row_by_row(checker, kin, geometry):
    """What the certifier's FCL check relies on to skip rows: the compiled kernel's distance
    of every capsule pair row equals FCL's for it, and a checked pair's distance is its
    closest row's (so the rows within the window always include the one that decides)."""
    from planner.kernels import Kernels

    q, r = _states(kin, geometry, 150, seed=8)
    cm = checker.collision
    kern = Kernels(checker)
    rows = cm.rows_of_pairs(range(len(cm.pairs)))
    assert len(rows) == len(cm.row_seg_a)
    for k in range(len(q)):
        *frames, row_dist = kern.capsule_frames(np.ascontiguousarray(q[k]), np.ascontiguousarray(r[k]), rows)
        fcl_rows = cm.fcl_rows(q[k], r[k], rows.tolist(), frames)
        assert np.allclose(row_dist, fcl_rows, atol=1e-6), k
        by_pair = [row_dist[np.isin(rows, cm.rows_of_pairs([p]))].min() for p in range(len(cm.pairs))]
        assert np.allclose(by_pair, cm.fcl_pair_distances(q[k], r[k]), atol=1e-6), k


def test_the_window_rows_are_the_rows_within_the_window_with_their_fcl_placements(checker, kin, geometry):
    """What the certifier hands FCL at its closest sample (Kernels.window_rows): exactly the
    rows of the pairs within the window that are themselves within it, placed as
    capsule_frames places them, and FCL's distance of each equals the kernel's."""
    from planner.kernels import Kernels

    q, r = _states(kin, geometry, 150, seed=9)
    cm = checker.collision
    kern = Kernels(checker)
    all_rows = cm.rows_of_pairs(range(len(cm.pairs)))
    asked = 0
    for k in range(len(q)):
        qk, rk = np.ascontiguousarray(q[k]), np.ascontiguousarray(r[k])
        quats_all, mids_all, row_dist = kern.capsule_frames(qk, rk, all_rows)
        pair_c = np.array([row_dist[cm.row_pair == p].min() for p in range(len(cm.pairs))])
        limit = float(np.sort(pair_c)[1]) + 1e-3  # the two closest pairs in the window
        rows, quats, mids = kern.window_rows(qk, rk, pair_c, limit)
        in_pairs = all_rows[pair_c[cm.row_pair] < limit]
        expected = in_pairs[row_dist[in_pairs] < limit]
        assert rows.tolist() == expected.tolist(), k
        segs = np.unique(np.concatenate([cm.row_seg_a[rows], cm.row_seg_b[rows]]))
        assert np.allclose(quats[segs], quats_all[segs]) and np.allclose(mids[segs], mids_all[segs]), k
        assert np.allclose(cm.fcl_rows(qk, rk, rows.tolist(), (quats, mids)), row_dist[rows], atol=1e-6), k
        asked += len(rows)
        none, _, _ = kern.window_rows(qk, rk, pair_c, float(pair_c.min()) - 1.0)
        assert len(none) == 0
    assert asked >= len(q)
