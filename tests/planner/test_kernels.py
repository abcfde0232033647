"""The compiled kernels compute exactly what the numpy reference computes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.kernels import Kernels, grid_seeds
from planner.screen import GridScreen


@pytest.fixture(scope="module")
def kernels(checker):
    return Kernels(checker)


def _states(kin, geometry, n, seed, widen=1.2):
    rng = np.random.default_rng(seed)
    poses = geometry.workspace_centre + rng.uniform(
        geometry.workspace_lower * widen, geometry.workspace_upper * widen, (n, 3)
    )
    r = kin.platform_from_pose(poses)
    q = kin.ik_platform(r)[:, 2]
    ok = np.all(np.isfinite(q), axis=1)
    return q[ok], r[ok]


def test_the_geometry_layout_reads_back_every_field(kernels, checker):
    """Every kernel reads the geometry from two flat buffers in one layout (state.py); its
    accessor gives back every field, bit for bit, and a field of the wrong shape is refused."""
    from planner.kernels import GEO_FIELDS, geometry_fields
    from planner.kernels.layout import flatten_geometry

    fields = geometry_fields(*kernels.flat)
    assert tuple(fields) == GEO_FIELDS
    g, kin = checker.geometry, checker.kin
    assert np.array_equal(fields["u"], kin.u) and np.array_equal(fields["ee_off"], kin.ee_offset)
    assert np.array_equal(fields["jbox"], np.vstack([g.joint_lower, g.joint_upper]))
    assert fields["margin"] == g.margin_mm and fields["eta_thr"] == g.eta_threshold
    assert len(fields["sol_i"]) == len(checker.collision.solids) and len(fields["pairs"]) == len(
        checker.collision.pairs
    )
    again = flatten_geometry({k: np.asarray(v) for k, v in fields.items()})
    assert all(np.array_equal(a, b, equal_nan=True) for a, b in zip(again, kernels.flat, strict=True))
    with pytest.raises(ValueError, match="u has shape"):
        flatten_geometry({**fields, "u": np.zeros(9)})
    with pytest.raises(ValueError, match="do not match"):
        flatten_geometry({k: v for k, v in fields.items() if k != "margin"})


@pytest.mark.parametrize("cutoff", [15.0, np.inf])
def test_kernel_evaluate_matches_numpy(kernels, checker, kin, geometry, cutoff):
    q, r = _states(kin, geometry, 3000, seed=21)
    r_k, reasons, eta, sigma, clear, pairs = kernels.evaluate(q, r, cutoff)
    ev = checker.evaluate(q, r, clearance_cutoff=cutoff, per_pair=True)
    assert np.array_equal(reasons, ev.reasons)
    assert np.allclose(eta, ev.eta, atol=1e-9)
    fin = np.isfinite(ev.sigma_max)
    assert np.array_equal(fin, np.isfinite(sigma)) and np.allclose(sigma[fin], ev.sigma_max[fin], rtol=1e-9)
    both = np.isfinite(ev.clearance_mm)
    assert np.array_equal(both, np.isfinite(clear))
    # Exact below the cutoff; above it both are lower bounds >= cutoff.
    assert np.allclose(np.minimum(clear[both], cutoff), np.minimum(ev.clearance_mm[both], cutoff), atol=1e-9)
    assert (reasons == 0).any() and (reasons & 32).any()  # valid and colliding states both seen


def test_kernel_newton_matches_numpy_from_grid_seeds(kernels, checker, aspect):
    rng = np.random.default_rng(22)
    cells = rng.choice(aspect.cells, 1500, replace=False)
    q = aspect.centre(np.stack(np.unravel_index(cells, aspect.shape), axis=1)) + rng.uniform(-0.008, 0.008, (1500, 3))
    seeds, found = aspect.seeds(q)
    seeds_k, found_k = grid_seeds(np.ascontiguousarray(q), *_seed_args(aspect))
    assert np.array_equal(found, found_k) and np.allclose(seeds, seeds_k, atol=1e-6)
    r_np, ok_np = checker.kin.fk_newton(q, seeds)
    r_k, reasons, *_ = kernels.evaluate(q, seeds, 15.0)
    assert np.array_equal(~ok_np, (reasons & 2) > 0)
    assert np.allclose(r_k[ok_np], r_np[ok_np], atol=1e-9)


def _seed_args(aspect):
    from planner.aspect import NEIGHBOUR_OFFSETS
    from planner.kernels import row_starts

    return (
        aspect.lower,
        1.0 / aspect.resolution,
        np.array(aspect.shape),
        aspect.cells,
        row_starts(aspect.cells, aspect.shape),
        aspect.quats,
        NEIGHBOUR_OFFSETS,
    )


def test_screen_agrees_with_grid_lookup(aspect, geometry):
    screen = GridScreen(aspect)
    rng = np.random.default_rng(23)
    pts = geometry.q_home + rng.uniform(-2.5, 2.5, (20000, 3))
    assert np.array_equal(screen.inside(pts), aspect.contains(pts))
    assert all(screen.point_inside(*p) == aspect.contains(p[None])[0] for p in pts[:300])
    # Polylines: the compiled check equals a dense numpy sampling at the same spacing.
    starts = aspect.sample_boundary(60, rng)
    polys = np.stack([starts, np.broadcast_to(geometry.q_home, starts.shape)], axis=1)
    fast = screen.paths_inside(polys)
    for poly, ok in zip(polys, fast):
        n = int(np.ceil(np.linalg.norm(poly[1] - poly[0]) / screen._spacing))
        t = np.linspace(0, 1, n + 1)[:, None]
        assert ok == bool(aspect.contains(poly[0] + t * (poly[1] - poly[0])).all())
    assert fast.any() and not fast.all()


def test_the_compiled_cache_is_dropped_when_any_kernel_source_changes(tmp_path):
    """numba would keep a caller's cached code after an edit to a callee's file."""
    from planner.kernels.cache import drop_stale_cache

    (tmp_path / "state.py").write_text("x = 1\n")
    cache = tmp_path / "__pycache__"
    cache.mkdir()
    (cache / "state._eval-1.py311.nbi").write_text("old")
    drop_stale_cache(tmp_path)  # no stamp yet: dropped
    assert not list(cache.glob("*.nbi")) and (cache / "kernels-sources.sha256").is_file()
    (cache / "state._eval-1.py311.nbi").write_text("compiled from these sources")
    drop_stale_cache(tmp_path)  # same sources: kept
    assert list(cache.glob("*.nbi"))
    (tmp_path / "linalg.py").write_text("y = 2\n")  # another file changed
    drop_stale_cache(tmp_path)
    assert not list(cache.glob("*.nbi"))


COLD_START_PROBE = """
import json, sys
import numpy as np
from numba.core.registry import CPUDispatcher
from planner.api import Planner, PlanRequest
from planner.aspect import load_or_build
from planner.geometry import load_geometry
from planner.paper import TABLE1_DEG
from planner.validity import ValidityChecker

checker = ValidityChecker(load_geometry())
aspect, _ = load_or_build(checker)
planner = Planner(checker, aspect)
planner.compile_kernels()

def loaded():
    return {f"{name}.{k}": len(v.signatures) for name, mod in list(sys.modules.items()) if name.startswith("planner")
            for k, v in vars(mod).items() if isinstance(v, CPUDispatcher)}

before = loaded()
starts = np.vstack([np.radians(TABLE1_DEG), aspect.sample_boundary(12, np.random.default_rng(5), checker=checker)])
for q0 in starts:
    for name in ("auto", "direct", "heuristic", "rrtconnect"):
        planner.plan(PlanRequest(q0, planner=name, timeout=5.0))
print(json.dumps({k: [before.get(k, 0), n] for k, n in loaded().items() if n != before.get(k, 0)}))
"""


def test_compile_kernels_loads_every_kernel_a_request_runs():
    """A one-shot command compiles before its request's deadline starts (Planner.compile_kernels);
    no kernel may then be compiled (or loaded from numba's cache) inside a request of the
    planners that need no field: Table 1 and boundary starts, each planner. (A fresh clone's
    first `qspm plan` from trial 3 once timed out compiling the grid screens inside its
    1 s, and the next certified in 1.5 s, compiling FCL's capsule frames.)"""
    import json
    import subprocess
    import sys

    from tests.conftest import REPO

    proc = subprocess.run(
        [sys.executable, "-c", COLD_START_PROBE], capture_output=True, text=True, timeout=300, cwd=REPO
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert json.loads(proc.stdout.strip().splitlines()[-1]) == {}


@settings(max_examples=300, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), scale_deg=st.floats(0.01, 3.0))
def test_the_simulated_devices_passive_reading_matches_numpy(kin, geometry, seed, scale_deg):
    """kernels.pose.passive_reading (the simulated encoder face's theta_2C) is
    Kinematics.fk_newton continued from the last rotation, then Kinematics.theta2c."""
    from drivers.sim.twin import passive_args
    from planner.kernels.pose import passive_reading

    q, r = _states(kin, geometry, 8, seed=seed % 10_000)
    step = np.random.default_rng(seed).normal(scale=np.radians(scale_deg), size=q.shape)
    args = passive_args(kin)
    assert args[-1] == 10
    for k in range(len(q)):
        # One state at a time, as the device called it (a batch iterates until every row converged).
        r_ref, ok_ref = kin.fk_newton(q[k : k + 1] + step[k], r[k : k + 1], iters=10)
        ok, r_k, t_k = passive_reading(q[k] + step[k], r[k], *args)
        assert ok == bool(ok_ref[0])
        if ok:
            # Both stop at the same 1e-11 loop-closure residual; what is left is rounding (the
            # encoder's quantum is 1.5e-3 rad).
            assert (
                np.allclose(r_k, r_ref[0], atol=1e-10)
                and abs(t_k - kin.theta2c(q[k : k + 1] + step[k], r_ref)[0]) < 1e-9
            )
        else:
            assert np.array_equal(r_k, r[k]) and np.isnan(t_k)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), noise_deg=st.sampled_from([0.0, 0.05, 0.5, 20.0]))
def test_the_encoder_services_poses_match_numpy(kin, geometry, seed, noise_deg):
    """kernels.pose.measured_poses (the encoder service's arm/measured_cp) is
    Kinematics.fk_theta2c in the operating mode, then pose, matrix_to_quat, eta and modes,
    on readings near and far from a closed loop (noise on Q and theta_2C)."""
    from planner.kernels.pose import measured_poses
    from planner.rotations import matrix_to_quat
    from services.encoder_service import pose_args

    q, r = _states(kin, geometry, 40, seed=seed % 10_000)
    rng = np.random.default_rng(seed)
    t2 = kin.theta2c(q, r) + rng.normal(scale=np.radians(noise_deg), size=len(q))
    q = q + rng.normal(scale=np.radians(noise_deg), size=q.shape)
    resid, pose, quat, eta, mode = measured_poses(q, t2, *pose_args(kin))
    r_ref, resid_ref = kin.fk_theta2c(q, t2)
    fin = np.isfinite(resid_ref)
    assert np.array_equal(fin, np.isfinite(resid))
    assert np.allclose(resid[fin], resid_ref[fin], atol=1e-9)
    good = fin & (resid_ref <= 1e-2)  # what the service publishes
    assert np.allclose(pose[good], kin.pose(r_ref[good]), atol=1e-9)
    assert np.allclose(quat[good], matrix_to_quat(kin.ee_rotation(r_ref[good])), atol=1e-9)
    assert np.allclose(eta[good], kin.eta(q[good], r_ref[good]), atol=1e-9)
    assert np.array_equal(mode[good], kin.modes(q[good], r_ref[good]))
