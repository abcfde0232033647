"""Compiled cell certificates of the aspect grid and the exact voxel traversal of polylines
over them (planner/bounds.py has the argument)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from planner.kernels.grid import bit_set, block_of


@njit(cache=True, inline="always")
def _angle_diff(a, b):
    """a - b wrapped to [-pi, pi] for angles already in [-pi, pi] (one branch, no fmod)."""
    d = a - b
    if d > math.pi:
        return d - 2.0 * math.pi
    if d < -math.pi:
        return d + 2.0 * math.pi
    return d


@njit(cache=True, nogil=True)
def cell_bounds(
    coords, shape, pos_map, eta, sigma, pair_clear, pose, ws, res, pair_coef, sigma_safety, sigma_ratio, margin, eta_thr
):
    """Lower bounds over each whole cell of A3 (cells given by grid coordinates, with the
    compact arrays of their centre values; pair_clear: per checked pair, its clearance or a
    lower bound of it). A cell gets bounds only if all 26 neighbours are A3 cells and
    sigma_max(J) varies by at most `sigma_ratio` over the 27 centres; else its bounds are
    -inf. The clearance bound is per pair, each with its own approach rate
    (bounds.pair_rate_coefficients, as the path certifier does). Returns (clearance lower
    bound mm, eta lower bound, pose margin lower bound rad, certified)."""
    n = coords.shape[0]
    h = 0.5 * math.sqrt(3.0) * res  # the cell's half diagonal (L2)
    clear_lb = np.full(n, -np.inf, dtype=np.float32)
    eta_lb = np.full(n, -np.inf, dtype=np.float32)
    pose_lb = np.full(n, -np.inf, dtype=np.float32)
    certified = np.zeros(n, dtype=np.bool_)
    s1, s2 = shape[1] * shape[2], shape[2]
    for c in range(n):
        i, j, k = coords[c, 0], coords[c, 1], coords[c, 2]
        if i < 1 or j < 1 or k < 1 or i >= shape[0] - 1 or j >= shape[1] - 1 or k >= shape[2] - 1:
            continue
        s_lo, s_hi = sigma[c], sigma[c]
        l_eta = 0.0
        l_pose = 0.0
        whole = True
        for di in range(-1, 2):
            for dj in range(-1, 2):
                for dk in range(-1, 2):
                    if di == 0 and dj == 0 and dk == 0:
                        continue
                    p = pos_map[(i + di) * s1 + (j + dj) * s2 + (k + dk)]
                    if p < 0:
                        whole = False
                        break
                    dist = res * math.sqrt(di * di + dj * dj + dk * dk)
                    s_lo = min(s_lo, sigma[p])
                    s_hi = max(s_hi, sigma[p])
                    l_eta = max(l_eta, abs(eta[p] - eta[c]) / dist)
                    for a in range(3):
                        l_pose = max(l_pose, abs(_angle_diff(pose[p, a], pose[c, a])) / dist)
                if not whole:
                    break
            if not whole:
                break
        if not whole or s_hi > sigma_ratio * s_lo:
            continue
        m = max(1.0, sigma_safety * s_hi)
        lb = np.inf
        for p in range(pair_clear.shape[1]):  # each pair's centre clearance less its own approach over h
            lb = min(lb, pair_clear[c, p] - (pair_coef[p, 0] + pair_coef[p, 1] * m) * h)
        clear_lb[c] = lb
        eta_lb[c] = eta[c] - sigma_safety * l_eta * h
        m = np.inf
        for a in range(3):
            m = min(m, pose[c, a] - ws[1, a], ws[2, a] - pose[c, a])
        pose_lb[c] = m - sigma_safety * l_pose * h
        certified[c] = clear_lb[c] >= margin and eta_lb[c] >= eta_thr and pose_lb[c] >= 0.0
    return clear_lb, eta_lb, pose_lb, certified


@njit(cache=True, nogil=True)
def _push(out, m, row):
    if m == out.shape[0]:
        out = np.concatenate((out, np.empty_like(out)))
    out[m, :] = row
    return out


@njit(cache=True, nogil=True)
def uncovered(wp, lower, inv_res, lo, hi, strides, words, block_clear, block_eta, min_gap):
    """Exact voxel traversal (Amanatides-Woo) of the polyline over the grid's cells (cell
    (i, j, k) is the closed box of half-width res/2 around its centre). The certified cells
    are a blocked bit screen (screen.GridScreen: box cell 0 at grid cell lo, far cell hi,
    one word per 4 x 4 x 4 block at `strides`), with per block the smallest clearance and
    eta bounds of its certified cells. Returns the parts of the polyline in cells that are
    not certified, as rows (segment_from, t_from, segment_to, t_to), a run of such cells
    merged across consecutive cells and segments; and, over the certified cells passed,
    how many, lower bounds of their clearance and eta (their blocks' smallest), and the L2
    length inside them; and the polyline's L2 length.

    Two parts less than min_gap (L2) apart are one: the exact certifier crosses the short
    run of certified cells between them in an interval or two, where two parts would each
    have paid their own end samples and set-up (min_gap = 0: every run of certified cells
    ends a part). Such a run counts as exact, not as covered."""
    out = np.empty((16, 4))
    row = np.empty(4)
    m = 0
    open_seg, open_t = -1, 0.0  # the uncovered run in progress
    close_seg, close_t, gap = -1, 0.0, 0.0  # where it ends if the certified run after it is long enough
    n_cells, min_clear, min_eta, covered, total = 0, np.inf, np.inf, 0.0, 0.0
    p = np.empty(3)
    cell = np.empty(3, dtype=np.int64)
    step = np.empty(3, dtype=np.int64)
    t_max = np.empty(3)
    t_delta = np.empty(3)
    for s in range(wp.shape[0] - 1):
        length = 0.0
        for a in range(3):
            p[a] = (wp[s, a] - lower[a]) * inv_res + 0.5  # cell index = floor(p)
            d = (wp[s + 1, a] - lower[a]) * inv_res + 0.5 - p[a]
            length += (wp[s + 1, a] - wp[s, a]) ** 2
            cell[a] = int(math.floor(p[a]))
            if d > 0:
                step[a], t_delta[a], t_max[a] = 1, 1.0 / d, (cell[a] + 1 - p[a]) / d
            elif d < 0:
                step[a], t_delta[a], t_max[a] = -1, -1.0 / d, (cell[a] - p[a]) / d
            else:
                step[a], t_delta[a], t_max[a] = 0, np.inf, np.inf
        length = math.sqrt(length)
        total += length
        t = 0.0
        for _ in range(1 << 24):  # bounded: a segment crosses at most the grid's extent in cells
            b0, b1, b2 = cell[0] - lo[0], cell[1] - lo[1], cell[2] - lo[2]  # box coordinates
            ok = False
            block = 0
            if 0 <= b0 <= hi[0] and 0 <= b1 <= hi[1] and 0 <= b2 <= hi[2]:
                block = block_of(strides, b0, b1, b2)
                ok = bit_set(words[block], b0, b1, b2)
            a = 0
            if t_max[1] < t_max[a]:
                a = 1
            if t_max[2] < t_max[a]:
                a = 2
            t_out = min(t_max[a], 1.0)
            if ok:
                n_cells += 1
                min_clear = min(min_clear, block_clear[block])
                min_eta = min(min_eta, block_eta[block])
                covered += (t_out - t) * length
                if open_seg >= 0:
                    if close_seg < 0:
                        close_seg, close_t, gap = s, t, 0.0
                    gap += (t_out - t) * length
                    if gap >= min_gap:
                        row[0], row[1], row[2], row[3] = open_seg, open_t, close_seg, close_t
                        out = _push(out, m, row)
                        m += 1
                        open_seg, close_seg = -1, -1
            elif close_seg >= 0:  # a short certified run: the part goes on through it
                covered -= gap
                close_seg = -1
            elif open_seg < 0:
                open_seg, open_t = s, t
            if t_max[a] >= 1.0:
                break
            t = t_max[a]
            cell[a] += step[a]
            t_max[a] += t_delta[a]
    if open_seg >= 0:
        if close_seg >= 0:  # the path ends in a short certified run after the part
            row[0], row[1], row[2], row[3] = open_seg, open_t, close_seg, close_t
        else:
            row[0], row[1], row[2], row[3] = open_seg, open_t, wp.shape[0] - 2, 1.0
        out = _push(out, m, row)
        m += 1
    return out[:m], n_cells, min_clear, min_eta, covered, total
