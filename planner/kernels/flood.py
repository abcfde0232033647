"""The aspect's flood fill, compiled: breadth-first from Q_C over face-neighbouring cells,
each new cell assembled by Newton from its parent's rotation (continuation keeps the
assembly branch) and checked exactly (state._eval_one)."""

from __future__ import annotations

import numpy as np
from numba import njit

from planner.kernels.state import _eval_one, _work


@njit(cache=True)
def _grow(a, n):
    out = np.empty((n,) + a.shape[1:], dtype=a.dtype)
    out[: a.shape[0]] = a
    return out


@njit(cache=True)
def flood_fill(
    home_idx, r_home, lower, res, shape, u, w0, uxw0, uw0, v0, cos_a2, offsets, ee_off, mode_signs, ws, jbox,
    eta_thr, margin, sol_i, sol_f, pairs, pair_slack, cutoff, iters,
):  # fmt: skip
    """A3 as the valid cells face-connected to home_idx. Returns (linear indices, rotations,
    eta, sigma_max(J), clearance) of the valid cells in breadth-first order, and how many
    cells were evaluated. Cells are checked at their centres, lower + index * res."""
    geo = (u, w0, uxw0, uw0, v0, cos_a2, offsets, ee_off, mode_signs, ws, jbox, eta_thr, margin, sol_i, sol_f, pairs, pair_slack)
    s1, s2 = shape[1] * shape[2], shape[2]
    seen = np.zeros(shape[0] * s1, dtype=np.bool_)
    cap = 1 << 16
    cells = np.empty(cap, dtype=np.int64)
    rots = np.empty((cap, 3, 3))
    eta = np.empty(cap)
    sigma = np.empty(cap)
    clear = np.empty(cap)
    work = _work(sol_i)
    pair_row = np.empty(pairs.shape[0])
    q = np.empty(3)
    r = np.empty((3, 3))
    home_lin = home_idx[0] * s1 + home_idx[1] * s2 + home_idx[2]
    for a in range(3):
        q[a] = lower[a] + home_idx[a] * res
    r[:, :] = r_home
    bits, e, sg, c = _eval_one(q, r, geo, work, cutoff, iters, pair_row)
    if bits != 0:
        return cells[:0], rots[:0], eta[:0], sigma[:0], clear[:0], 1
    seen[home_lin] = True
    cells[0], rots[0], eta[0], sigma[0], clear[0] = home_lin, r, e, sg, c
    n, head, evaluated = 1, 0, 1
    while head < n:  # bounded: every cell enters the queue at most once
        lin = cells[head]
        i, rem = lin // s1, lin % s1
        j, k = rem // s2, rem % s2
        for f in range(6):
            ni, nj, nk = i, j, k
            if f == 0:
                ni += 1
            elif f == 1:
                ni -= 1
            elif f == 2:
                nj += 1
            elif f == 3:
                nj -= 1
            elif f == 4:
                nk += 1
            else:
                nk -= 1
            if ni < 0 or nj < 0 or nk < 0 or ni >= shape[0] or nj >= shape[1] or nk >= shape[2]:
                continue
            nl = ni * s1 + nj * s2 + nk
            if seen[nl]:
                continue
            seen[nl] = True
            evaluated += 1
            q[0], q[1], q[2] = lower[0] + ni * res, lower[1] + nj * res, lower[2] + nk * res
            r[:, :] = rots[head]
            bits, e, sg, c = _eval_one(q, r, geo, work, cutoff, iters, pair_row)
            if bits != 0:
                continue
            if n == cells.shape[0]:
                cells, rots = _grow(cells, 2 * n), _grow(rots, 2 * n)
                eta, sigma, clear = _grow(eta, 2 * n), _grow(sigma, 2 * n), _grow(clear, 2 * n)
            cells[n], rots[n], eta[n], sigma[n], clear[n] = nl, r, e, sg, c
            n += 1
        head += 1
    return cells[:n], rots[:n], eta[:n], sigma[:n], clear[:n], evaluated
