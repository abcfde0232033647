"""One compiled call per certification request: the cells' traversal, the adaptive exact
certifier on the parts the cells leave (kernels/certify.py) and the figures, from the
certifier's constants in flat arrays; and the exact check of a request's ends."""

from __future__ import annotations

import numpy as np
from numba import njit

from planner.kernels.cells import uncovered
from planner.kernels.certify import certify_parts
from planner.kernels.grid import _inside, grid_seeds
from planner.kernels.layout import _geometry
from planner.kernels.state import _evaluate, window_rows


@njit(cache=True, nogil=True)
def grid_check(q, lower, inv_res, shape, cells, row_start, quats, neighbours, gf, gi, iters):
    """The exact check of a few states seeded from the aspect grid, in one call (grid_seeds,
    then the state check): (found: the state's cell or a neighbour is an A3 cell, reason
    bits). Clearances are computed only as far as the margin decides (cutoff = margin), so
    the bits are the exact check's. gf, gi: the geometry (state.py's layout)."""
    margin = _geometry(gf, gi)[12]
    seeds, found = grid_seeds(q, lower, inv_res, shape, cells, row_start, quats, neighbours)
    _, reasons, _, _, _, _ = _evaluate(q, seeds, gf, gi, margin, iters)
    return found, reasons


# The certifier's constants and small index arrays, flat (certifier_flat in planner/certify.py
# builds them), so that certify_request is one call of 13 arguments instead of three calls
# (uncovered, certify_parts, window_rows) of 45: each call from Python costs a dispatch and
# each argument an unboxing.
CF_FIXED = 11  # lower (3), inv_res, cutoff, sigma_safety, eta_near, eta_fine, min_step, max_step, fcl_limit
CI_FIXED = 16  # iters, max_samples, n_rows, n_solids + 1, shape (3), lo (3), hi (3), strides (3)


@njit(cache=True, inline="always")
def _certifier_params(cf, ci, n_pairs):
    """certifier_flat's layout read back as views: (lower, inv_res, cutoff, sigma_safety,
    eta_near, eta_fine, min_step, max_step, fcl_limit, pair_coef, row_radii, iters,
    max_samples, shape, lo, hi, strides, neighbours, seg_offset, seg_solid, row_pair, row_a,
    row_b)."""
    n_rows, n_off = ci[2], ci[3]
    pair_coef = cf[CF_FIXED : CF_FIXED + 4 * n_pairs].reshape((n_pairs, 4))
    row_radii = cf[CF_FIXED + 4 * n_pairs : CF_FIXED + 4 * n_pairs + n_rows]
    s = CI_FIXED
    neighbours = ci[s : s + 78].reshape((26, 3))
    s += 78
    seg_offset = ci[s : s + n_off]
    s += n_off
    n_seg = seg_offset[n_off - 1]
    seg_solid = ci[s : s + n_seg]
    s += n_seg
    row_pair = ci[s : s + n_rows]
    row_a = ci[s + n_rows : s + 2 * n_rows]
    row_b = ci[s + 2 * n_rows : s + 3 * n_rows]
    return (
        cf[0:3],
        cf[3],
        cf[4],
        cf[5],
        cf[6],
        cf[7],
        cf[8],
        cf[9],
        cf[10],
        pair_coef,
        row_radii,
        ci[0],
        ci[1],
        ci[4:7],
        ci[7:10],
        ci[10:13],
        ci[13:16],
        neighbours,
        seg_offset,
        seg_solid,
        row_pair,
        row_a,
        row_b,
    )


OUT_LEN = 20  # certify_request's figures: see its docstring


@njit(cache=True, nogil=True)
def certify_request(
    wp,
    use_cells,
    merge_gap,
    words,
    block_clear,
    block_eta,
    cells,
    row_start,
    quats,
    gf,
    gi,
    cf,
    ci,
    rad_wp,
    lip,
    lip_max,
):
    """A polyline's whole certification but FCL's call, in one compiled call: the certified
    cells' traversal (cells.uncovered; use_cells = False: the whole polyline is one exact
    part), the adaptive exact certifier on the parts it leaves (certify_parts) and, at the
    closest exact sample, the capsule pair rows FCL must see with their placements
    (state.window_rows, limit fcl_limit). Returns (out, rows, quats, mids); out holds
    status, reason bits, exact samples, max step, min eta, min clearance, continuous
    clearance, max sigma_J (certify_parts' figures, [0:8]), then n_parts, n_cells, the
    cells' clearance and eta bounds, covered and total L2 length ([8:14]), the failing
    state ([14:17]) and the closest sample ([17:20], where FCL may refuse). gf, gi: the geometry
    (state.py's layout); cf, ci: the certifier's (certifier_flat); words, block_clear,
    block_eta: the certified cells' screen; cells, row_start, quats: the aspect's seeds;
    rad_wp: the execution tube's radius per waypoint (all 0: the line; else no cells, the
    whole polyline exact), lip: per A3 cell the eta and pose difference quotients (2, n),
    and lip_max their largest (2,), the bound where a sample's cell is not an A3 cell."""
    (
        lower,
        inv_res,
        cutoff,
        sigma_safety,
        eta_near,
        eta_fine,
        min_step,
        max_step,
        fcl_limit,
        pair_coef,
        row_radii,
        iters,
        max_samples,
        shape,
        lo,
        hi,
        strides,
        neighbours,
        seg_offset,
        seg_solid,
        row_pair,
        row_a,
        row_b,
    ) = _certifier_params(cf, ci, gi[1])
    out = np.zeros(OUT_LEN)
    tube_on = np.any(rad_wp > 0.0)
    tube = (sigma_safety, lip[0], lip[1], lip_max[0], lip_max[1], lower, inv_res, shape, cells, row_start)
    if use_cells and not tube_on:
        parts, n_cells, cell_clear, cell_eta, covered, total = uncovered(
            wp, lower, inv_res, lo, hi, strides, words, block_clear, block_eta, merge_gap
        )
    else:
        parts = np.array([[0.0, 0.0, wp.shape[0] - 2.0, 1.0]])
        n_cells, cell_clear, cell_eta, covered, total = 0, np.inf, np.inf, 0.0, 0.0
    out[8], out[9], out[10], out[11], out[12], out[13] = parts.shape[0], n_cells, cell_clear, cell_eta, covered, total
    no_rows = np.empty(0, dtype=np.int64)
    if parts.shape[0] == 0:
        return out, no_rows, np.empty((0, 4)), np.empty((0, 3))
    status, bits, fail_q, n, max_h, min_eta, min_clear, cont, max_sigma, q_min, r_min, pairs_min = certify_parts(
        wp,
        parts,
        lower,
        inv_res,
        shape,
        cells,
        row_start,
        quats,
        neighbours,
        gf,
        gi,
        cutoff,
        iters,
        pair_coef,
        sigma_safety,
        eta_near,
        eta_fine,
        min_step,
        max_samples,
        max_step,
        rad_wp,
        tube,
    )
    out[0], out[1], out[2], out[3], out[4], out[5], out[6], out[7] = (
        status,
        bits,
        n,
        max_h,
        min_eta,
        min_clear,
        cont,
        max_sigma,
    )
    out[14:17] = fail_q
    out[17:20] = q_min
    if status != 0:
        return out, no_rows, np.empty((0, 4)), np.empty((0, 3))
    rows, quats_f, mids = window_rows(
        q_min, r_min, gf, gi, seg_offset, seg_solid, row_pair, row_a, row_b, row_radii, pairs_min, fcl_limit
    )
    return out, rows, quats_f, mids


@njit(cache=True, nogil=True)
def check_ends(
    q,
    n_check,
    lower,
    inv_res,
    shape,
    cells,
    row_start,
    quats,
    neighbours,
    gf,
    gi,
    iters,
    flat,
    origin,
    s_inv_res,
    hi,
    strides,
):
    """A request's ends in one call: grid_check of the first n_check rows of q (the goal's
    verdict may be known already) and, for every row, whether its cell is in the screen
    (grid._inside; flat .. strides: GridScreen's arguments), where a planner can start
    from it. Returns (3, N) int64: found (Aspect.touches), reason bits, inside; the rows
    not checked have found = 1 and no reason bits."""
    out = np.zeros((3, q.shape[0]), dtype=np.int64)
    for k in range(n_check, q.shape[0]):
        out[0, k] = 1
    if n_check > 0:
        found, reasons = grid_check(
            q[:n_check], lower, inv_res, shape, cells, row_start, quats, neighbours, gf, gi, iters
        )
        for k in range(n_check):
            out[0, k] = found[k]
            out[1, k] = reasons[k]
    for k in range(q.shape[0]):
        out[2, k] = _inside(flat, origin, s_inv_res, hi, strides, q[k, 0], q[k, 1], q[k, 2])
    return out
