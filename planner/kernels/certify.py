"""Compiled adaptive certification of a sampled path (the bound is stated in planner/certify.py)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from planner.kernels.grid import cell_position, grid_seeds, sample_polyline
from planner.kernels.layout import _geometry
from planner.kernels.state import _eval_one, _relative_pose, _work


@njit(cache=True, nogil=True)
def _rot_angle(ra, rb):
    """Angle of rb ra^T, from |rb - ra|_F = 2 sqrt(2) sin(angle / 2): exactly 0 for equal
    matrices even when they are not quite orthonormal (seeds are stored in float32), where
    acos((trace - 1) / 2) reads 2e-4 rad and would fail every step shorter than that."""
    s = 0.0
    for i in range(3):
        for k in range(3):
            s += (rb[i, k] - ra[i, k]) ** 2
    return 2.0 * math.asin(min(1.0, math.sqrt(s) / (2.0 * math.sqrt(2.0))))


@njit(cache=True, nogil=True)
def _grow(a, n):
    """A copy of a with twice the rows, the first n kept (the sample pool is append-only)."""
    out = np.empty((2 * a.shape[0],) + a.shape[1:])
    out[:n] = a[:n]
    return out


@njit(cache=True, inline="always")
def _turn_rate(ja, jb, qa, qb, h, sigma_max, sigma_safety):
    """How fast (rad per rad of |dq|_2) the platform can turn along the interval qa -> qb:
    the larger of |J d| at its two ends (d = the interval's unit direction, the one the
    motion takes) plus (sigma_safety - 1) * sigma_max, the change of J inside the interval
    that the sigma_max-only bound sigma_safety * sigma_max allows too (planner/bounds.py)."""
    g = 0.0
    if h > 0.0:
        d0, d1, d2 = (qb[0] - qa[0]) / h, (qb[1] - qa[1]) / h, (qb[2] - qa[2]) / h
        for jm in (ja, jb):
            s = 0.0
            for i in range(3):
                x = jm[i, 0] * d0 + jm[i, 1] * d1 + jm[i, 2] * d2
                s += x * x
            g = max(g, math.sqrt(s))
    return g + (sigma_safety - 1.0) * sigma_max


@njit(cache=True, nogil=True)
def _record(m, pq, pr, pe, ps, pj, pc, geo, work, cutoff, iters, row, best_row, q_min, r_min, min_clear):
    """Check pool sample m (seed in pr[m]) and store its numbers (pj[m]: the Jacobian J,
    pc[m]: the per-pair clearances); track the closest sample. Returns (reason bits, the
    minimum clearance so far)."""
    bits, e, sg, c = _eval_one(pq[m], pr[m], geo, work, cutoff, iters, row)
    if bits != 0:
        return bits, min_clear
    pe[m], ps[m] = e, sg
    pj[m] = work[0][4]  # J, which _eval_one computed for eta (every valid sample has it)
    pc[m, :] = row
    if c < min_clear:
        min_clear = c
        q_min[:] = pq[m]
        r_min[:, :] = pr[m]
        best_row[:] = row
    return 0, min_clear


@njit(cache=True, nogil=True)
def _tube_bits(q, r, eta, rho, geo, tube, tmp, re):
    """Reason bits for a sample whose rho-ball (L2, rad) is not all inside the joint box,
    W_app and eta >= eta_thr (the clearance is the split rule's, per pair). Bounds: a joint
    moves by at most rho; eta and each W_app pose angle change by at most SIGMA_SAFETY *
    L * rho, L the largest difference quotient of the sample's grid cell with its 26
    neighbours (the certified cells' own rule, planner/bounds.py), the whole grid's largest
    where the sample's cell is not an A3 cell. tube: (sigma_safety, l_eta, l_pose,
    l_eta_max, l_pose_max, lower, inv_res, shape, cells, row_start)."""
    if rho <= 0.0:
        return 0
    sigma_safety, l_eta, l_pose, l_eta_max, l_pose_max, lower, inv_res, shape, cells, row_start = tube
    ee_off, ws, jbox, eta_thr = geo[7], geo[9], geo[10], geo[11]
    bits = 0
    for i in range(3):
        if q[i] - rho < jbox[0, i] or q[i] + rho > jbox[1, i]:
            bits |= 1  # JOINT_BOX
    le, lp = l_eta_max, l_pose_max
    i0 = int(round((q[0] - lower[0]) * inv_res))
    i1 = int(round((q[1] - lower[1]) * inv_res))
    i2 = int(round((q[2] - lower[2]) * inv_res))
    if 0 <= i0 < shape[0] and 0 <= i1 < shape[1] and 0 <= i2 < shape[2]:
        lin = (i0 * shape[1] + i1) * shape[2] + i2
        pos = cell_position(cells, row_start, lin, shape[2])
        if pos < cells.shape[0] and cells[pos] == lin:
            le, lp = l_eta[pos], l_pose[pos]
    if eta - sigma_safety * le * rho < eta_thr:
        bits |= 16  # SINGULAR
    _relative_pose(r, ee_off, ws, re, tmp)
    pad = sigma_safety * lp * rho
    for i in range(3):
        if tmp[i] - pad < ws[1, i] or tmp[i] + pad > ws[2, i]:
            bits |= 8  # OUTSIDE_WORKSPACE
            break
    return bits


@njit(cache=True, nogil=True)
def certify_path(
    q0,
    r0,
    geo,
    cutoff,
    iters,
    pair_coef,
    sigma_safety,
    eta_near,
    eta_fine,
    min_step,
    max_samples,
    rad0,
    tube,
):
    """Adaptive exact certification of a sampled path (see certify.py for the bound).

    q0, r0: initial samples (waypoints included) and their seeds; rad0: the execution tube's
    radius at each (rad; all 0: the line alone, whose continuous motion keeps margin / 2;
    else every state within the radius keeps the full margin, eta and W_app: _tube_bits and
    the split rule's per-pair pads); tube: _tube_bits' bounds; geo: the geometry's
    fields as one tuple (state._geometry) (called from certify_parts only: inside compiled code a tuple costs
    nothing, unlike at a call from Python); pair_coef: per checked pair,
    bounds.pair_joint_rate_coefficients (the proximal reach per joint, times that joint's
    step |dq_i|; the platform part, times max(1, w) |dq|_2). Returns
    (status, bits, fail_q, n_samples, max_h, min_eta, min_clear, continuous, max_sigma,
    q_min, r_min, pairs_min) with status 0 ok, 1 invalid sample, 2 not certifiable below
    min_step (3: rotation step), 4 sample budget exhausted.

    Long on purpose: the bisection loop, its sample pool and the running minima stay in one
    compiled function so numba keeps them local (a call per interval costs more than the
    check it would wrap)."""
    margin = geo[12]
    n_pairs = geo[15].shape[0]
    cap = max(4 * q0.shape[0], 64)
    pq = np.empty((cap, 3))
    pr = np.empty((cap, 3, 3))
    pe = np.empty(cap)
    ps = np.empty(cap)
    pj = np.empty((cap, 3, 3))
    pc = np.empty((cap, n_pairs))
    prad = np.empty(cap)
    sigma_safety_t = tube[0]
    # per pair, the L2 reach of its proximal links (|dq_i| <= |dq|_2 each: Cauchy-Schwarz)
    prox = np.empty(n_pairs)
    for p in range(n_pairs):
        prox[p] = math.sqrt(pair_coef[p, 0] ** 2 + pair_coef[p, 1] ** 2 + pair_coef[p, 2] ** 2)
    # The continuous motion keeps margin / 2 (the line) or, within the tube, margin * (1 + r / r_max) / 2 for
    # an interval of radius r: the full margin where the tube is whole, today's margin / 2 where it narrows
    # to a start on dA3 (planner/tube.py).
    rho_full = 0.0
    for k in range(rad0.shape[0]):
        rho_full = max(rho_full, rad0[k])
    tube_on = rho_full > 0.0
    t_tmp = np.empty(3)
    t_re = np.empty((3, 3))
    row = np.empty(n_pairs)
    best_row = np.full(n_pairs, np.inf)
    work = _work(geo[13])
    fail_q = np.zeros(3)
    q_min = np.zeros(3)
    r_min = np.eye(3)
    min_clear = np.inf
    n = 0
    for k in range(q0.shape[0]):
        pq[n] = q0[k]
        pr[n] = r0[k]
        prad[n] = rad0[k]
        bits, min_clear = _record(
            n, pq, pr, pe, ps, pj, pc, geo, work, cutoff, iters, row, best_row, q_min, r_min, min_clear
        )
        if bits == 0 and tube_on:
            bits = _tube_bits(pq[n], pr[n], pe[n], prad[n], geo, tube, t_tmp, t_re)
        if bits != 0:
            fail_q[:] = q0[k]
            return 1, bits, fail_q, n + 1, 0.0, 0.0, 0.0, 0.0, 0.0, q_min, r_min, best_row
        n += 1
    stack = np.empty((2 * cap + 64, 2), dtype=np.int64)
    top = 0
    for k in range(q0.shape[0] - 1, 0, -1):  # intervals, left first when popped
        stack[top, 0] = k - 1
        stack[top, 1] = k
        top += 1
    max_h = 0.0
    cont = np.inf
    while top > 0:
        top -= 1
        a, b = stack[top, 0], stack[top, 1]
        dx, dy, dz = pq[b, 0] - pq[a, 0], pq[b, 1] - pq[a, 1], pq[b, 2] - pq[a, 2]
        h = math.sqrt(dx**2 + dy**2 + dz**2)
        s_j = _turn_rate(pj[a], pj[b], pq[a], pq[b], h, max(ps[a], ps[b]), sigma_safety)
        m_sig = max(1.0, s_j)
        dx, dy, dz = abs(dx), abs(dy), abs(dz)  # each joint's own step
        rho = max(prad[a], prad[b])
        m_any = max(1.0, sigma_safety_t * max(ps[a], ps[b]))  # the platform's turn rate in any direction
        slack = np.inf  # the tightest pair: its two ends' clearances less its approach over h
        for p in range(n_pairs):
            move = pair_coef[p, 0] * dx + pair_coef[p, 1] * dy + pair_coef[p, 2] * dz + pair_coef[p, 3] * m_sig * h
            # and twice what a state rho away from the interval may have come closer
            move += 2.0 * rho * (prox[p] + pair_coef[p, 3] * m_any)
            sl = pc[a, p] + pc[b, p] - move
            if sl < slack:
                slack = sl
        rot = _rot_angle(pr[a], pr[b])
        # Split when the bound fails, when the rotation step exceeds what J allows, near a
        # singularity (fine steps), or when sigma_max differs by > 10 % between the ends
        # (then J may vary inside by more than the 1.25 safety factor covers).
        need = margin * (1.0 + min(1.0, rho / rho_full)) if tube_on else margin
        split = slack < need or rot > s_j * h + 1e-9 or (min(pe[a], pe[b]) < eta_near and h > eta_fine)
        split = split or (max(ps[a], ps[b]) > 1.1 * min(ps[a], ps[b]) and h > eta_fine)
        if not split:
            if h > max_h:
                max_h = h
            if slack / 2 < cont:
                cont = slack / 2
            continue
        if h < min_step:
            fail_q[:] = pq[a]
            return 3 if rot > s_j * h + 1e-9 else 2, 0, fail_q, n, max_h, 0.0, 0.0, 0.0, 0.0, q_min, r_min, best_row
        if n >= max_samples:
            return 4, 0, fail_q, n, max_h, 0.0, 0.0, 0.0, 0.0, q_min, r_min, best_row
        if n == pq.shape[0]:  # grow the pool
            pq, pr, pe, ps, pj, pc = _grow(pq, n), _grow(pr, n), _grow(pe, n), _grow(ps, n), _grow(pj, n), _grow(pc, n)
            prad = _grow(prad, n)
        if top + 2 > stack.shape[0]:
            st2 = np.empty((2 * stack.shape[0], 2), dtype=np.int64)
            st2[:top] = stack[:top]
            stack = st2
        m = n
        for c in range(3):
            pq[m, c] = 0.5 * (pq[a, c] + pq[b, c])
        pr[m] = pr[a]  # continuation: seeded by the left neighbour's exact rotation
        prad[m] = rho
        bits, min_clear = _record(
            m, pq, pr, pe, ps, pj, pc, geo, work, cutoff, iters, row, best_row, q_min, r_min, min_clear
        )
        if bits == 0 and tube_on:
            bits = _tube_bits(pq[m], pr[m], pe[m], rho, geo, tube, t_tmp, t_re)
        if bits != 0:
            fail_q[:] = pq[m]
            return 1, bits, fail_q, n + 1, max_h, 0.0, 0.0, 0.0, 0.0, q_min, r_min, best_row
        n += 1
        stack[top, 0], stack[top, 1] = m, b
        stack[top + 1, 0], stack[top + 1, 1] = a, m
        top += 2
    min_eta = np.inf
    max_sigma = 0.0
    for k in range(n):
        min_eta = min(min_eta, pe[k])
        max_sigma = max(max_sigma, ps[k])
    return 0, 0, fail_q, n, max_h, min_eta, min_clear, cont, max_sigma, q_min, r_min, best_row


@njit(cache=True, nogil=True)
def _part(wp, s0, t0, s1, t1):
    """The sub-polyline of wp from (segment s0, t0) to (segment s1, t1), repeated points
    dropped (no motion); t = 0 and t = 1 give the waypoints themselves, bit for bit."""
    out = np.empty((s1 - s0 + 2, 3))
    for c in range(3):
        out[0, c] = (
            wp[s0, c] if t0 == 0.0 else (wp[s0 + 1, c] if t0 == 1.0 else wp[s0, c] + t0 * (wp[s0 + 1, c] - wp[s0, c]))
        )
    k = 1
    for i in range(s0 + 1, s1 + 2):
        for c in range(3):
            if i <= s1:
                v = wp[i, c]
            elif t1 == 1.0:
                v = wp[s1 + 1, c]
            elif t1 == 0.0:
                v = wp[s1, c]
            else:
                v = wp[s1, c] + t1 * (wp[s1 + 1, c] - wp[s1, c])
            out[k, c] = v
        if out[k, 0] != out[k - 1, 0] or out[k, 1] != out[k - 1, 1] or out[k, 2] != out[k - 1, 2]:
            k += 1
    if k == 1:  # no motion at all: the one state, twice
        out[1] = out[0]
        k = 2
    return out[:k]


@njit(cache=True, nogil=True)
def _tube_samples(wp, rad_wp, step):
    """The tube's initial samples: sample_polyline's points of wp (repeated waypoints
    dropped), each with the larger radius of its segment's two ends (a waypoint: of both
    segments it joins)."""
    keep = np.ones(wp.shape[0], dtype=np.bool_)
    rad = rad_wp.copy()
    last = 0
    for k in range(1, wp.shape[0]):
        if wp[k, 0] == wp[last, 0] and wp[k, 1] == wp[last, 1] and wp[k, 2] == wp[last, 2]:
            keep[k] = False
            rad[last] = max(rad[last], rad[k])
        else:
            last = k
    pts = wp[keep]
    r = rad[keep]
    if pts.shape[0] == 1:
        return np.vstack((pts, pts)), np.array([r[0], r[0]])
    q = sample_polyline(pts, step)
    out = np.empty(q.shape[0])
    i = 0
    out[0] = r[0]  # an end keeps its own radius (a start on dA3: none); the intervals take the larger
    for k in range(pts.shape[0] - 1):
        d = pts[k + 1] - pts[k]
        n = max(1, int(math.ceil(math.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2) / step)))
        seg = max(r[k], r[k + 1])
        for j in range(1, n + 1):
            i += 1
            out[i] = seg
            if j == n:  # a waypoint: its own radius (the intervals beside it take the larger of their ends)
                out[i] = r[k + 1]
    return q, out


@njit(cache=True, nogil=True)
def certify_parts(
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
):
    """Every part of a polyline (rows (s0, t0, s1, t1) of kernels.uncovered) through the
    adaptive exact certifier, in one call: each part sampled at max_step, seeded from the
    aspect grid (grid_seeds), certified by certify_path; the figures are combined over the
    parts. Returns certify_path's tuple over all parts (status 5: a sample outside the
    aspect grid). gf, gi: the geometry (state.py's layout). rad_wp: the execution tube's
    radius at each waypoint (all 0: the line alone); with a tube, parts must be the whole
    polyline, sampled with each sample's radius the larger of its segment's ends'."""
    geo = _geometry(gf, gi)
    pairs = geo[15]
    n_total = 0
    max_h = 0.0
    min_eta = np.inf
    min_clear = np.inf
    cont = np.inf
    max_sigma = 0.0
    q_min = np.zeros(3)
    r_min = np.eye(3)
    pairs_min = np.full(pairs.shape[0], np.inf)
    fail_q = np.zeros(3)
    tube_on = np.any(rad_wp > 0.0)
    for p in range(parts.shape[0]):
        if tube_on:
            q, rad = _tube_samples(wp, rad_wp, max_step)
        else:
            piece = _part(wp, int(parts[p, 0]), parts[p, 1], int(parts[p, 2]), parts[p, 3])
            q = sample_polyline(piece, max_step)
            rad = np.zeros(q.shape[0])
        seeds, found = grid_seeds(q, lower, inv_res, shape, cells, row_start, quats, neighbours)
        for k in range(q.shape[0]):
            if not found[k]:
                fail_q[:] = q[k]
                return 5, 0, fail_q, n_total + q.shape[0], max_h, 0.0, 0.0, 0.0, 0.0, q_min, r_min, pairs_min
        status, bits, fq, n, h, e, c, cn, sg, qm, rm, pm = certify_path(
            q,
            seeds,
            geo,
            cutoff,
            iters,
            pair_coef,
            sigma_safety,
            eta_near,
            eta_fine,
            min_step,
            max_samples - n_total,
            rad,
            tube,
        )
        n_total += n
        if status != 0:
            return status, bits, fq, n_total, max_h, 0.0, 0.0, 0.0, 0.0, q_min, r_min, pairs_min
        max_h = max(max_h, h)
        min_eta = min(min_eta, e)
        cont = min(cont, cn)
        max_sigma = max(max_sigma, sg)
        if c < min_clear:
            min_clear = c
            q_min[:] = qm
            r_min[:, :] = rm
            pairs_min[:] = pm
    return 0, 0, fail_q, n_total, max_h, min_eta, min_clear, cont, max_sigma, q_min, r_min, pairs_min
