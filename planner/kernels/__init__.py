"""Compiled (numba) kernels for the hot loops: the exact per-state check, certification and the
grid screen.

They compute exactly what the numpy code in kinematics.py, validity.py and collision.py
computes (that code stays the reference, and the tests hold the two equal); they only
avoid numpy's per-call overhead, which dominates at the few hundred states a path has.

A geometry reaches the kernels as two flat buffers (gf, gi) in the one layout that
kernels/layout.py defines (GEO_FIXED, GEO_VARIABLE) and reads back (layout._geometry), built
once from the public attributes of `Kinematics` and `CollisionModel` by `pack_geometry`.
"""

from __future__ import annotations

import numpy as np

from planner.kernels.cache import drop_stale_cache
from planner.kernels.cells import cell_bounds, uncovered
from planner.kernels.certify import certify_parts
from planner.kernels.flood import next_wave
from planner.kernels.grid import (
    all_inside,
    cell_position,
    first_inside,
    first_template,
    grid_seeds,
    point_inside,
    row_starts,
    sample_polyline,
    shortcut_indices,
    template_feasible,
    template_search,
)
from planner.kernels.layout import GEO_FIELDS, flatten_geometry, geometry_fields
from planner.kernels.request import CF_FIXED, CI_FIXED, certify_request, check_ends, grid_check
from planner.kernels.state import (
    KIND_EE,
    KIND_U,
    KIND_V,
    KIND_W,
    _evaluate,
    capsule_frames,
    relative_poses,
    window_rows,
)
from planner.validity import COLLISION, JOINT_BOX, NO_ASSEMBLY, OUTSIDE_WORKSPACE, SINGULAR, WRONG_MODE, ValidityChecker

__all__ = [
    "GEO_FIELDS",
    "Kernels",
    "all_inside",
    "capsule_frames",
    "window_rows",
    "cell_bounds",
    "cell_position",
    "certify_parts",
    "certify_request",
    "check_ends",
    "CF_FIXED",
    "CI_FIXED",
    "first_inside",
    "next_wave",
    "first_template",
    "grid_check",
    "grid_seeds",
    "point_inside",
    "relative_poses",
    "row_starts",
    "sample_polyline",
    "shortcut_indices",
    "template_feasible",
    "template_search",
    "uncovered",
    "geometry_fields",
    "pack_geometry",
]

drop_stale_cache()  # before any kernel runs (numba loads its cache at the first call)

# The kernels hard-code the reason bits; keep them equal to validity.py's.
assert (JOINT_BOX, NO_ASSEMBLY, WRONG_MODE, OUTSIDE_WORKSPACE, SINGULAR, COLLISION) == (1, 2, 4, 8, 16, 32)


def pack_geometry(checker: ValidityChecker) -> tuple[np.ndarray, np.ndarray]:
    """The checker's geometry, kinematics and solids in the kernels' layout: (gf, gi)."""
    g, kin, cm = checker.geometry, checker.kin, checker.collision
    kinds = {"u": KIND_U, "w": KIND_W, "v": KIND_V}
    n_arcs = len(cm.arc_ends)
    sol_i = np.zeros((len(cm.solids), 5), dtype=np.int64)
    sol_f = np.zeros((len(cm.solids), 3))
    for k, s in enumerate(cm.solids):
        if k < n_arcs:
            e = cm.arc_ends[k]
            sol_i[k] = (kinds[e[0]], e[1], kinds[e[2]], e[3], s.n_segments)
            sol_f[k] = (cm.arc_radius[k], 0.0, s.capsule_radius)
        else:
            rad = cm.radials[k - n_arcs]
            kind, leg = (KIND_EE, 0) if rad.axis == "ee_z" else (KIND_U, "ABC".index(rad.axis[-1]))
            sol_i[k] = (kind, leg, kind, leg, -1)
            sol_f[k] = (rad.from_mm, rad.to_mm, rad.radius_mm)
    pairs = np.array(cm.pairs, dtype=np.int64).reshape(-1, 2)
    slack = np.full(len(pairs), np.nan)
    for col, k in enumerate(cm.bounded_pairs):
        slack[k] = cm.bound_slack[col]
    return flatten_geometry(
        {
            "u": kin.u,
            "w0": kin.w0,
            "uxw0": kin.uxw0,
            "uw0": kin.uw0,
            "v0": kin.v0,
            "cos_a2": kin.cos_a2,
            "offsets": g.joint_offsets,
            "ee_off": kin.ee_offset,
            "mode_signs": g.mode_signs[g.operating_mode - 1],
            "ws": np.vstack([g.workspace_centre, g.workspace_lower, g.workspace_upper]),
            "jbox": np.vstack([g.joint_lower, g.joint_upper]),
            "eta_thr": float(g.eta_threshold),
            "margin": float(g.margin_mm),
            "sol_i": sol_i,
            "sol_f": sol_f,
            "pairs": pairs,
            "pair_slack": slack,
        }
    )


class Kernels:
    """One geometry packed for the kernels, plus the batched state check the planner calls."""

    def __init__(self, checker: ValidityChecker) -> None:
        self.checker = checker
        self.flat = pack_geometry(checker)  # (gf, gi): every kernel's geometry arguments
        self.seg_offset = np.asarray(checker.collision.seg_offset, dtype=np.int64)
        self.collision = checker.collision
        self._no_rows = np.zeros(0, dtype=np.int64)

    def evaluate(self, q: np.ndarray, r_seed: np.ndarray, cutoff: float, newton_iters: int = 8):
        """Assemble (Newton from seeds) and check states: (R, reasons, eta, sigma_max, clearance, pair_clearance)."""
        q = np.ascontiguousarray(np.atleast_2d(q), dtype=float)
        r_seed = np.ascontiguousarray(np.asarray(r_seed, dtype=float).reshape(-1, 3, 3))
        return _evaluate(q, r_seed, *self.flat, float(cutoff), int(newton_iters))

    def capsule_frames(self, q: np.ndarray, r: np.ndarray, rows: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
        """FCL placement (quaternions, midpoints) of every capsule of one assembled state, and
        the kernel's distance of each capsule pair row given (CollisionModel's rows)."""
        rows = self._no_rows if rows is None else rows
        cm = self.collision
        return capsule_frames(
            q, r, *self.flat, self.seg_offset, cm.row_seg_a[rows], cm.row_seg_b[rows], cm.row_radii[rows]
        )

    def window_rows(
        self, q: np.ndarray, r: np.ndarray, pair_clearance: np.ndarray, limit: float
    ) -> tuple[np.ndarray, ...]:
        """The capsule pair rows within limit at one assembled state and their FCL placements
        (state.window_rows): what the certifier hands FCL at its closest sample."""
        cm = self.collision
        return window_rows(
            q,
            r,
            *self.flat,
            self.seg_offset,
            cm.seg_solid,
            cm.row_pair,
            cm.row_seg_a,
            cm.row_seg_b,
            cm.row_radii,
            pair_clearance,
            float(limit),
        )
