"""Compiled grid screen over the aspect A3 (membership of points and polylines), grid seeds
for the platform rotation, and the certifier's initial sampling of a polyline."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from planner.kernels.linalg import _dot


@njit(cache=True, inline="always")
def block_of(strides, i0, i1, i2):
    """The word of box cell (i0, i1, i2) in a blocked bit screen (screen.GridScreen: one
    int64 word per block of 4 x 4 x 4 cells, `strides` per block)."""
    return (i0 >> 2) * strides[0] + (i1 >> 2) * strides[1] + (i2 >> 2) * strides[2]


@njit(cache=True, inline="always")
def bit_set(word, i0, i1, i2):
    """Whether box cell (i0, i1, i2)'s bit is set in its block's word (as screen._bit_of)."""
    return (word >> (((i0 & 3) << 4) | ((i1 & 3) << 2) | (i2 & 3))) & 1 != 0


@njit(cache=True, nogil=True)
def _inside(flat, origin, inv_res, hi, strides, x, y, z):
    """Whether the point's cell is in the screen (nearest cell centre; outside the box: no)."""
    i0 = int(round((x - origin[0]) * inv_res))
    i1 = int(round((y - origin[1]) * inv_res))
    i2 = int(round((z - origin[2]) * inv_res))
    i0 = min(max(i0, 0), hi[0])
    i1 = min(max(i1, 0), hi[1])
    i2 = min(max(i2, 0), hi[2])
    return bit_set(flat[block_of(strides, i0, i1, i2)], i0, i1, i2)


point_inside = _inside


@njit(cache=True, nogil=True)
def _polyline_inside(flat, origin, inv_res, hi, strides, wp, spacing, coarse):
    """All points of the polyline at <= spacing inside A3; stride-`coarse` points first."""
    for i in range(wp.shape[0]):
        if not _inside(flat, origin, inv_res, hi, strides, wp[i, 0], wp[i, 1], wp[i, 2]):
            return False
    return _segments_inside(flat, origin, inv_res, hi, strides, wp, spacing, coarse)


@njit(cache=True, nogil=True)
def _segments_inside(flat, origin, inv_res, hi, strides, wp, spacing, coarse):
    """The polyline's points between its waypoints (the waypoints themselves are not
    checked), every `coarse`-th of each segment first: an infeasible polyline is usually
    dropped after a handful of lookups."""
    return _first_miss(flat, origin, inv_res, hi, strides, wp, spacing, coarse)[0] < 0


@njit(cache=True, inline="always")
def _segment_points(wp, s, spacing):
    """Segment s's check points t_i / m, i = 1 .. m - 1 (its ends are the waypoints)."""
    a, b = wp[s], wp[s + 1]
    return max(1, int(math.ceil(math.sqrt((b[0] - a[0]) ** 2 + (b[1] - a[1]) ** 2 + (b[2] - a[2]) ** 2) / spacing)))


@njit(cache=True, inline="always")
def _point_inside(flat, origin, inv_res, hi, strides, wp, s, t):
    a, b = wp[s], wp[s + 1]
    return _inside(
        flat, origin, inv_res, hi, strides, a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), a[2] + t * (b[2] - a[2])
    )


@njit(cache=True, nogil=True)
def _first_miss(flat, origin, inv_res, hi, strides, wp, spacing, coarse):
    """_segments_inside's check, telling where it failed: (segment, t) of the first point
    found outside, segment -1 when every point is inside."""
    k = wp.shape[0]
    for phase in range(2):
        for s in range(k - 1):
            m = _segment_points(wp, s, spacing)
            # phase 0: t_i = coarse, 2 coarse, ...; phase 1: the others
            first, stride = (coarse, coarse) if phase == 0 else (1, 1)
            for t_i in range(first, m, stride):
                if phase == 1 and t_i % coarse == 0:
                    continue
                if not _point_inside(flat, origin, inv_res, hi, strides, wp, s, t_i / m):
                    return s, t_i / m
    return -1, 0.0


@njit(cache=True, nogil=True)
def first_inside(flat, origin, inv_res, hi, strides, wps, spacing, coarse):
    """Index of the first polyline (candidates come cheapest first) fully inside A3, or -1."""
    for c in range(wps.shape[0]):
        if _polyline_inside(flat, origin, inv_res, hi, strides, wps[c], spacing, coarse):
            return c
    return -1


@njit(cache=True, nogil=True)
def shortcut_indices(flat, origin, inv_res, hi, strides, pts, reach, spacing, coarse):
    """Greedy any-angle shortening of a point path: from each kept point, the farthest of the
    next `reach` points a straight segment reaches inside the screen (else the next point).
    Indices of the kept points, first and last included."""
    n = pts.shape[0]
    out = np.empty(n, dtype=np.int64)
    out[0] = 0
    kept = 1
    seg = np.empty((2, 3))
    i = 0
    while i < n - 1:
        j = i + 1
        seg[0, :] = pts[i]
        for cand in range(min(n - 1, i + reach), i + 1, -1):  # farthest first
            seg[1, :] = pts[cand]
            if _polyline_inside(flat, origin, inv_res, hi, strides, seg, spacing, coarse):
                j = cand
                break
        out[kept] = j
        kept += 1
        i = j
    return out[:kept]


@njit(cache=True, nogil=True)
def all_inside(flat, origin, inv_res, hi, strides, wps, spacing, coarse):
    out = np.zeros(wps.shape[0], dtype=np.bool_)
    for c in range(wps.shape[0]):
        out[c] = _polyline_inside(flat, origin, inv_res, hi, strides, wps[c], spacing, coarse)
    return out


@njit(cache=True, nogil=True)
def _template_waypoints(q0, qf, e1, e2, c1, c2, sign, length, wp):
    """Q1 and Q2 of the template row (c1, c2, sign) into wp (rows 1 and 2): Q1 = Q0 + d/3 +
    h, Q2 = Q0 + 2d/3 + sign h, h = L (c1 e1 + c2 e2)."""
    for k in range(3):
        h = length * (c1 * e1[k] + c2 * e2[k])
        wp[1, k] = q0[k] + (qf[k] - q0[k]) / 3.0 + h
        wp[2, k] = q0[k] + 2.0 * (qf[k] - q0[k]) / 3.0 + sign * h


@njit(cache=True, nogil=True)
def first_template(flat, origin, inv_res, hi, strides, q0, qf, e1, e2, coef, spacing, coarse):
    """first_inside for the cis/trans family generated on the fly (no arrays per candidate).

    coef rows are (c1, c2, trans) sorted by path length: Q1 = Q0 + d/3 + L*(c1 e1 + c2 e2),
    Q2 = Q0 + 2d/3 +/- L*(c1 e1 + c2 e2). Returns the first feasible row, or -1.

    Fail first: consecutive candidates are neighbours in the bundle and usually meet the
    same obstacle, so each is first tried at its own check point nearest to where the last
    one left A3 (the same segment, the same fraction t). That only reorders a candidate's
    checks: the rows found are the same, after a lookup or two per infeasible candidate
    instead of a coarse pass over its segments."""
    d = qf - q0
    length = math.sqrt(_dot(d, d))
    # The ends are every candidate's: checked once, then only Q1, Q2 and the segments.
    if not (
        _inside(flat, origin, inv_res, hi, strides, q0[0], q0[1], q0[2])
        and _inside(flat, origin, inv_res, hi, strides, qf[0], qf[1], qf[2])
    ):
        return -1
    wp = np.empty((4, 3))
    wp[0, :] = q0
    wp[3, :] = qf
    miss_s, miss_t = -1, 0.0  # where the last candidate was found outside A3
    for c in range(coef.shape[0]):
        _template_waypoints(q0, qf, e1, e2, coef[c, 0], coef[c, 1], -1.0 if coef[c, 2] > 0.5 else 1.0, length, wp)
        if not (
            _inside(flat, origin, inv_res, hi, strides, wp[1, 0], wp[1, 1], wp[1, 2])
            and _inside(flat, origin, inv_res, hi, strides, wp[2, 0], wp[2, 1], wp[2, 2])
        ):
            continue
        if miss_s >= 0:
            m = _segment_points(wp, miss_s, spacing)
            t_i = min(m - 1, max(1, int(round(miss_t * m))))
            if m > 1 and not _point_inside(flat, origin, inv_res, hi, strides, wp, miss_s, t_i / m):
                continue
        s, t = _first_miss(flat, origin, inv_res, hi, strides, wp, spacing, coarse)
        if s < 0:
            return c
        miss_s, miss_t = s, t
    return -1


@njit(cache=True, nogil=True)
def template_feasible(flat, origin, inv_res, hi, strides, q0, qf, e1, e2, coef, limit, spacing, coarse):
    """The first `limit` feasible rows of the template, in its (cheapest-first) order: the
    heuristic's alternatives when its winner fails the exact check."""
    out = np.empty(max(limit, 0), dtype=np.int64)
    n, start = 0, 0
    while n < limit and start < coef.shape[0]:
        k = first_template(flat, origin, inv_res, hi, strides, q0, qf, e1, e2, coef[start:], spacing, coarse)
        if k < 0:
            break
        out[n] = start + k
        n += 1
        start += k + 1
    return out[:n]


@njit(cache=True, nogil=True)
def _polyline_length(wp):
    total = 0.0
    for s in range(wp.shape[0] - 1):
        total += math.sqrt(_dot(wp[s + 1] - wp[s], wp[s + 1] - wp[s]))
    return total


@njit(cache=True, nogil=True)
def template_search(
    flat, origin, inv_res, hi, strides, q0, qf, e1, e2, coef, params, step, refine, spacing, coarse, out
):
    """The heuristic's whole grid search in one call: the first feasible template row (as
    first_template), then its deviation refined between the previous step and the winner
    (`refine` + 1 values, the winner last: it passed already) for its zeta and morphology,
    keeping the shortest feasible (the first). `params` rows are (zeta, delta, trans) of `coef`'s rows.
    Writes the winner's 4 waypoints to `out`; returns (row, refined delta, path length), row
    -1 if none."""
    k = first_template(flat, origin, inv_res, hi, strides, q0, qf, e1, e2, coef, spacing, coarse)
    if k < 0:
        return -1, 0.0, 0.0
    zeta, top, sign = params[k, 0], params[k, 1], -1.0 if params[k, 2] > 0.5 else 1.0
    length = math.sqrt(_dot(qf - q0, qf - q0))
    lo = max(1e-4, top - step)
    wp = np.empty((4, 3))
    wp[0, :] = q0
    wp[3, :] = qf
    out[0, :] = q0
    out[3, :] = qf
    # A path's length grows with its deviation (both families), so the first feasible
    # value, smallest deviation first, is the shortest: the rest are not checked.
    for i in range(refine + 1):
        delta = top if i == refine else lo + i * (top - lo) / refine  # numpy.linspace's values
        t = math.tan(delta) / 3.0
        _template_waypoints(q0, qf, e1, e2, math.cos(zeta) * t, math.sin(zeta) * t, sign, length, wp)
        if i == refine or _polyline_inside(flat, origin, inv_res, hi, strides, wp, spacing, coarse):
            out[1:3, :] = wp[1:3, :]
            return k, delta, _polyline_length(wp)
    return k, top, _polyline_length(out)  # (not reached: the winner itself is the last value)


@njit(cache=True, nogil=True)
def cell_position(cells, row_start, lin, n2):
    """Where grid cell `lin` sits in the sorted `cells`, searched only among its own row's
    cells (row_start[r] = first position of row r = lin // n2): a handful of cached
    probes instead of a binary search over every A3 cell, which missed the cache at each
    step."""
    r = lin // n2
    lo, hi = row_start[r], row_start[r + 1]
    while lo < hi:
        mid = (lo + hi) >> 1
        if cells[mid] < lin:
            lo = mid + 1
        else:
            hi = mid
    return lo


def row_starts(cells: np.ndarray, shape) -> np.ndarray:
    """cell_position's index: for each (i, j) row of the grid, the position in the sorted
    `cells` of its first cell (one more entry for the end)."""
    rows = np.arange(int(shape[0]) * int(shape[1]) + 1, dtype=np.int64) * int(shape[2])
    return np.searchsorted(cells, rows).astype(np.int64)


@njit(cache=True, nogil=True)
def grid_seeds(q, lower, inv_res, shape, cells, row_start, quats, neighbours):
    """Platform-rotation seeds from the nearest A3 cell or an A3 neighbour (as Aspect.seeds)."""
    n = q.shape[0]
    out = np.empty((n, 3, 3))
    found = np.zeros(n, dtype=np.bool_)
    for s in range(n):
        i0 = int(round((q[s, 0] - lower[0]) * inv_res))
        i1 = int(round((q[s, 1] - lower[1]) * inv_res))
        i2 = int(round((q[s, 2] - lower[2]) * inv_res))
        for o in range(neighbours.shape[0] + 1):
            j0, j1, j2 = i0, i1, i2
            if o > 0:
                j0 += neighbours[o - 1, 0]
                j1 += neighbours[o - 1, 1]
                j2 += neighbours[o - 1, 2]
            if j0 < 0 or j1 < 0 or j2 < 0 or j0 >= shape[0] or j1 >= shape[1] or j2 >= shape[2]:
                continue
            lin = (j0 * shape[1] + j1) * shape[2] + j2
            pos = cell_position(cells, row_start, lin, shape[2])
            if pos < cells.shape[0] and cells[pos] == lin:
                w, x, y, z = float(quats[pos, 0]), float(quats[pos, 1]), float(quats[pos, 2]), float(quats[pos, 3])
                nq = math.sqrt(w * w + x * x + y * y + z * z)
                w, x, y, z = w / nq, x / nq, y / nq, z / nq
                out[s, 0, 0] = 1 - 2 * (y * y + z * z)
                out[s, 0, 1] = 2 * (x * y - z * w)
                out[s, 0, 2] = 2 * (x * z + y * w)
                out[s, 1, 0] = 2 * (x * y + z * w)
                out[s, 1, 1] = 1 - 2 * (x * x + z * z)
                out[s, 1, 2] = 2 * (y * z - x * w)
                out[s, 2, 0] = 2 * (x * z - y * w)
                out[s, 2, 1] = 2 * (y * z + x * w)
                out[s, 2, 2] = 1 - 2 * (x * x + y * y)
                found[s] = True
                break
        if not found[s]:
            for a in range(3):
                for b in range(3):
                    out[s, a, b] = 1.0 if a == b else 0.0
    return out, found


@njit(cache=True, nogil=True)
def sample_polyline(wp, step):
    """Points along the polyline with L2 spacing <= step, waypoints included: the
    certifier's initial samples."""
    total = 1
    for k in range(wp.shape[0] - 1):
        seg = math.sqrt(_dot(wp[k + 1] - wp[k], wp[k + 1] - wp[k]))
        total += max(1, int(math.ceil(seg / step)))
    out = np.empty((total, 3))
    out[0] = wp[0]
    i = 1
    for k in range(wp.shape[0] - 1):
        d = wp[k + 1] - wp[k]
        n = max(1, int(math.ceil(math.sqrt(_dot(d, d)) / step)))
        for j in range(1, n + 1):
            for c in range(3):
                out[i, c] = wp[k, c] + d[c] * j / n
            i += 1
    return out
