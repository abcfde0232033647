"""The validity checker says why a state is invalid."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import Q_C_DEG, TABLE1_DEG


@pytest.mark.parametrize("q_deg", [*TABLE1_DEG.tolist(), Q_C_DEG.tolist()])
def test_paper_points_are_valid(checker, q_deg):
    rep = checker.check(np.radians(q_deg))
    assert rep.valid, rep.reasons
    assert rep.mode == 3
    assert rep.eta >= 0.02


def test_outside_joint_box(checker):
    rep = checker.check(np.radians([-45.0 + 181.0, 11.9, -101.9]))
    assert "outside_joint_box" in rep.reasons


def test_outside_workspace(checker, kin, geometry):
    # A pose just past the psi_r limit, taken through IK so it assembles in m3.
    pose = geometry.workspace_centre + np.radians([80.0, 0.0, 0.0])
    q = kin.ik(pose[None])[0, 2]
    rep = checker.check(q, seed=kin.platform_from_pose(pose[None])[0])
    assert "outside_workspace" in rep.reasons


def test_singular_configuration(checker, kin):
    # Fold leg A's elbow onto its platform axis: B_AA = 0 (a serial singularity).
    q = np.radians(Q_C_DEG)
    r = np.eye(3)
    for turn in np.linspace(0, np.pi, 721):
        qq = q + np.array([turn, 0, 0])
        rr, ok = kin.fk_newton(qq[None], r[None])
        if not ok[0]:
            break
        r = rr[0]
        if kin.eta(qq[None], rr)[0] < 0.02:
            rep = checker.check(qq, seed=r)
            # Where eta drops below the threshold the mode's sign triple is about to flip: the
            # checker must name the singularity, and may already see the other mode.
            assert "singular" in rep.reasons or "wrong_working_mode" in rep.reasons
            return
    pytest.fail("no singular configuration reached by turning joint A")


def test_batch_and_single_agree(checker, kin, geometry):
    rng = np.random.default_rng(11)
    poses = geometry.workspace_centre + rng.uniform(
        geometry.workspace_lower * 1.2, geometry.workspace_upper * 1.2, (40, 3)
    )
    r = kin.platform_from_pose(poses)
    q = kin.ik_platform(r)[:, 2]
    ok = np.all(np.isfinite(q), axis=1)
    ev = checker.evaluate(q[ok], r[ok])
    for k, (qk, rk) in enumerate(zip(q[ok], r[ok])):
        assert checker.check(qk, seed=rk).valid == bool(ev.valid[k])


def test_non_finite_input_is_rejected(checker):
    with pytest.raises(ValueError):
        checker.check(np.array([np.nan, 0, 0]))
