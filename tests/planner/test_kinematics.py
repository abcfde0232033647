"""Kinematics properties: FK after IK is the identity, J matches finite differences."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.rotations import matrix_to_zxz, rotation_angle, wrap_pi, zxz_to_matrix
from tests.conftest import Q_C_DEG, TABLE1_DEG


def _random_poses(geometry, n, seed=0):
    rng = np.random.default_rng(seed)
    return geometry.workspace_centre + rng.uniform(geometry.workspace_lower, geometry.workspace_upper, (n, 3))


def test_ik_of_centre_is_q_c_in_m3(kin):
    q = kin.ik(np.radians([[135.0, 54.7, 0.0]]))[0, 2]
    assert np.allclose(np.degrees(q), Q_C_DEG, atol=0.05)


def test_home_is_isotropic(kin):
    q = np.radians(Q_C_DEG)[None]
    r = np.eye(3)[None]
    assert np.allclose(kin.jacobian(q, r)[0], np.eye(3), atol=1e-12)
    assert abs(kin.eta(q, r)[0] - 1.0) < 1e-12
    assert kin.modes(q, r)[0] == 3


def test_fk_of_ik_is_identity_for_1000_poses_in_every_mode(kin, geometry):
    poses = _random_poses(geometry, 1000)
    r = kin.platform_from_pose(poses)
    qs = kin.ik_platform(r)  # (N, 8, 3)
    checked = 0
    for m in range(8):
        q = qs[:, m]
        ok = np.all(np.isfinite(q), axis=1)
        assert ok.mean() > 0.5, f"IK of mode {m + 1} missing too often"
        q, rr, pp = q[ok], r[ok], poses[ok]
        # The branch really is mode m+1, and the loop closes.
        # (a sample right at a serial singularity has an ambiguous sign: allow 1 in 1000)
        assert np.mean(kin.modes(q, rr) == m + 1) > 0.999
        assert np.abs(kin.constraint(q, rr)).max() < 1e-9
        # FK from the full reading (Q, theta_2C) in the mode is unique and returns the pose.
        t2c = kin.theta2c(q, rr)
        r_fk, resid = kin.fk_theta2c(q, t2c, mode=m + 1)
        assert resid.max() < 1e-9
        p_fk = kin.pose(r_fk)
        assert np.abs(wrap_pi(p_fk - pp)).max() < 1e-7
        # Joint readings stay inside Q_C +/- 180 deg.
        assert np.all(np.abs(q - geometry.joint_offsets) <= np.pi + 1e-12)
        checked += len(q)
    assert checked >= 8 * 500


def test_fk_from_q_alone_finds_the_assembly(kin, geometry):
    poses = _random_poses(geometry, 60, seed=1)
    r = kin.platform_from_pose(poses)
    q = kin.ik_platform(r)[:, 2]
    for qi, ri in zip(q, r):
        sols = kin.fk_all(qi)
        assert min(float(rotation_angle(s.rotation @ ri.T)) for s in sols) < 1e-7


def test_table1_poses_are_in_m3_with_published_ranges(kin):
    for q_deg in TABLE1_DEG:
        sol = kin.fk_mode(np.radians(q_deg), 3)
        assert sol is not None
        assert 0.3 <= sol.eta <= 0.52
        pr = np.degrees(kin.relative_pose(kin.pose(sol.rotation[None])[0]))
        assert np.all(np.abs(pr) <= [75, 55, 75])


def test_jacobian_matches_finite_differences(kin, geometry):
    poses = _random_poses(geometry, 40, seed=2)
    r = kin.platform_from_pose(poses)
    q = kin.ik_platform(r)[:, 2]
    h = 1e-6
    j = kin.jacobian(q, r)
    for col in range(3):
        dq = np.zeros(3)
        dq[col] = h
        rp, okp = kin.fk_newton(q + dq, r)
        rm, okm = kin.fk_newton(q - dq, r)
        assert okp.all() and okm.all()
        # omega from the rotation increment: skew(omega) ~ (R+ - R-) R^T / 2h
        w = (rp - rm) @ np.transpose(r, (0, 2, 1)) / (2 * h)
        omega = np.stack([w[:, 2, 1], w[:, 0, 2], w[:, 1, 0]], axis=1)
        scale = np.maximum(1.0, np.abs(j[:, :, col]).max(axis=1))
        assert np.abs(omega - j[:, :, col]).max(axis=1).max() / scale.min() < 1e-5


angles = st.floats(-np.pi + 1e-3, np.pi - 1e-3)


@settings(max_examples=300, deadline=None)
@given(angles, st.floats(0.01, np.pi - 0.01), angles)
def test_zxz_round_trip(psi, theta, phi):
    p = np.array([psi, theta, phi])
    back = matrix_to_zxz(zxz_to_matrix(p))
    assert np.allclose(zxz_to_matrix(back), zxz_to_matrix(p), atol=1e-12)
    assert np.abs(wrap_pi(back - p)).max() < 1e-6


@settings(max_examples=200, deadline=None)
@given(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1), st.integers(1, 8))
def test_fk_ik_property(a, b, c, mode):
    kin = _kin()  # session fixtures cannot be used inside @given
    g = kin.geometry
    unit = (np.array([a, b, c]) + 1) / 2
    pose = g.workspace_centre + g.workspace_lower + unit * (g.workspace_upper - g.workspace_lower)
    r = kin.platform_from_pose(pose[None])
    q = kin.ik_platform(r)[0, mode - 1]
    if not np.all(np.isfinite(q)):
        return
    r_fk, resid = kin.fk_theta2c(q[None], kin.theta2c(q[None], r), mode=mode)
    assert resid[0] < 1e-9
    assert rotation_angle(r_fk[0] @ r[0].T) < 1e-7


_KIN = []


def _kin():
    if not _KIN:
        from planner.geometry import load_geometry
        from planner.kinematics import Kinematics

        _KIN.append(Kinematics(load_geometry()))
    return _KIN[0]
