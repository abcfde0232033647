"""Compiled geometry of one state: intermediate and platform axes, Newton assembly, the
solids' capsule segments, and the exact per-state check (the numpy reference is
kinematics.py + validity.py + collision.py; tests hold the two equal)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from planner.kernels.layout import _geometry
from planner.kernels.linalg import _cross, _dexterity, _dot, _expmap_left, _inv3, _wrap

KIND_U, KIND_W, KIND_V, KIND_EE = 0, 1, 2, 3


@njit(cache=True, inline="always")
def _w_axes(q, u, w0, uxw0, uw0, offsets, w):
    for i in range(3):
        th = q[i] - offsets[i]
        c, s = math.cos(th), math.sin(th)
        for k in range(3):
            w[i, k] = w0[i, k] * c + uxw0[i, k] * s + u[i, k] * uw0[i] * (1 - c)


@njit(cache=True, inline="always")
def _v_axes(r, v0, v):
    for i in range(3):
        for k in range(3):
            v[i, k] = r[k, 0] * v0[i, 0] + r[k, 1] * v0[i, 1] + r[k, 2] * v0[i, 2]


@njit(cache=True, nogil=True)
def _newton(q, r, u, w0, uxw0, uw0, v0, cos_a2, offsets, iters, w, v, jac, inv, f, delta, row):
    """Loop closure by Newton from the seed in r (updated in place); True when converged.
    w, v, jac, inv (3x3) and f, delta, row (3) are caller-owned work buffers."""
    _w_axes(q, u, w0, uxw0, uw0, offsets, w)
    for _ in range(iters):
        _v_axes(r, v0, v)
        fmax = 0.0
        for i in range(3):
            f[i] = _dot(w[i], v[i]) - cos_a2[i]
            fmax = max(fmax, abs(f[i]))
            _cross(v[i], w[i], row)
            jac[i, :] = row
        if fmax < 1e-11:
            break
        if _inv3(jac, inv) == 0.0:
            return False
        for k in range(3):
            delta[k] = -(inv[k, 0] * f[0] + inv[k, 1] * f[1] + inv[k, 2] * f[2])
        step = math.sqrt(_dot(delta, delta))
        if step > 0.5:
            for k in range(3):
                delta[k] *= 0.5 / step
        _expmap_left(delta, r)
    _v_axes(r, v0, v)
    for i in range(3):
        if abs(_dot(w[i], v[i]) - cos_a2[i]) >= 1e-9:
            return False
    return True


@njit(cache=True, inline="always")
def _seg_dist(p1, q1, p2, q2):
    """Distance between segments (Ericson, RTCD 5.1.9), as collision.segment_distance; in
    scalars, so that the hot loop allocates nothing."""
    d1x, d1y, d1z = q1[0] - p1[0], q1[1] - p1[1], q1[2] - p1[2]
    d2x, d2y, d2z = q2[0] - p2[0], q2[1] - p2[1], q2[2] - p2[2]
    rx, ry, rz = p1[0] - p2[0], p1[1] - p2[1], p1[2] - p2[2]
    a = d1x * d1x + d1y * d1y + d1z * d1z
    e = d2x * d2x + d2y * d2y + d2z * d2z
    f = d2x * rx + d2y * ry + d2z * rz
    c = d1x * rx + d1y * ry + d1z * rz
    b = d1x * d2x + d1y * d2y + d1z * d2z
    denom = a * e - b * b
    s = 0.0
    if denom > 1e-12 * a * e:
        s = min(1.0, max(0.0, (b * f - c * e) / denom))
    t = (b * s + f) / e
    if t < 0.0:
        s = min(1.0, max(0.0, -c / a))
    elif t > 1.0:
        s = min(1.0, max(0.0, (b - c) / a))
    t = min(1.0, max(0.0, t))
    dx = rx + d1x * s - d2x * t
    dy = ry + d1y * s - d2y * t
    dz = rz + d1z * s - d2z * t
    return math.sqrt(dx * dx + dy * dy + dz * dz)


@njit(cache=True, inline="always")
def _angle_to_arc(dx, dy, dz, a, b):
    """Angular distance from direction d to the great-circle arc a -> b (scalar math, no arrays)."""
    nx = a[1] * b[2] - a[2] * b[1]
    ny = a[2] * b[0] - a[0] * b[2]
    nz = a[0] * b[1] - a[1] * b[0]
    nn = max(math.sqrt(nx * nx + ny * ny + nz * nz), 1e-15)
    nx, ny, nz = nx / nn, ny / nn, nz / nn
    dn = dx * nx + dy * ny + dz * nz
    px, py, pz = dx - dn * nx, dy - dn * ny, dz - dn * nz
    # (a x p) . n >= 0 and (p x b) . n >= 0: the foot of d lies on the arc.
    s1 = (a[1] * pz - a[2] * py) * nx + (a[2] * px - a[0] * pz) * ny + (a[0] * py - a[1] * px) * nz
    s2 = (py * b[2] - pz * b[1]) * nx + (pz * b[0] - px * b[2]) * ny + (px * b[1] - py * b[0]) * nz
    if s1 >= 0 and s2 >= 0:
        return math.atan2(abs(dn), math.sqrt(px * px + py * py + pz * pz))
    da = dx * a[0] + dy * a[1] + dz * a[2]
    db = dx * b[0] + dy * b[1] + dz * b[2]
    return math.acos(min(1.0, max(-1.0, max(da, db))))


@njit(cache=True, inline="always")
def _solid_dirs(k, sol_i, u, w, v, ee_z, a, b):
    ka, la, kb, lb = sol_i[k, 0], sol_i[k, 1], sol_i[k, 2], sol_i[k, 3]
    for idx in range(2):
        kind = ka if idx == 0 else kb
        leg = la if idx == 0 else lb
        out = a if idx == 0 else b
        for c in range(3):
            if kind == 0:
                out[c] = u[leg, c]
            elif kind == 1:
                out[c] = w[leg, c]
            elif kind == 2:
                out[c] = v[leg, c]
            else:
                out[c] = ee_z[c]


@njit(cache=True, inline="always")
def _solid_segments(k, sol_i, sol_f, a, b, pts):
    """Capsule axis end points of solid k from its end directions, as a polyline written
    into pts (segment j runs from pts[j] to pts[j + 1]); returns the number of segments."""
    n = sol_i[k, 4]
    if n < 0:  # radial
        for c in range(3):
            pts[0, c] = a[c] * sol_f[k, 0]
            pts[1, c] = a[c] * sol_f[k, 1]
        return 1
    cab = min(1.0, max(-1.0, _dot(a, b)))
    ang = math.acos(cab)
    px, py, pz = b[0] - a[0] * cab, b[1] - a[1] * cab, b[2] - a[2] * cab
    pn = max(math.sqrt(px * px + py * py + pz * pz), 1e-15)
    px, py, pz = px / pn, py / pn, pz / pn
    radius = sol_f[k, 0]
    # cos/sin of j * ang / n by the angle-sum recurrence: two calls instead of 2 (n + 1), a
    # twentieth of a state's check; 2e-14 mm from the direct values on 7000 states.
    cd, sd = math.cos(ang / n), math.sin(ang / n)
    ct, st = 1.0, 0.0
    for j in range(n + 1):
        pts[j, 0] = (a[0] * ct + px * st) * radius
        pts[j, 1] = (a[1] * ct + py * st) * radius
        pts[j, 2] = (a[2] * ct + pz * st) * radius
        ct, st = ct * cd - st * sd, st * cd + ct * sd
    return n


@njit(cache=True, inline="always")
def _relative_pose(r, ee_off, ws, re, out):
    """The end-effector pose (psi, theta, phi) relative to W_app's centre, into out; re gets
    the end-effector rotation."""
    for a_ in range(3):
        for c in range(3):
            re[a_, c] = r[a_, 0] * ee_off[0, c] + r[a_, 1] * ee_off[1, c] + r[a_, 2] * ee_off[2, c]
    theta = math.acos(min(1.0, max(-1.0, re[2, 2])))
    psi = _wrap(math.atan2(re[0, 2], -re[1, 2]))
    phi = _wrap(math.atan2(re[2, 0], re[2, 1]))
    out[0] = _wrap(psi - ws[0, 0])
    out[1] = _wrap(theta - ws[0, 1])
    out[2] = _wrap(phi - ws[0, 2])


@njit(cache=True, nogil=True)
def relative_poses(r, ee_off, ws):
    """Relative poses (n, 3) of assembled states (n, 3, 3): what W_app's faces are checked on."""
    n = r.shape[0]
    out = np.empty((n, 3))
    re = np.empty((3, 3))
    for s in range(n):
        _relative_pose(r[s], ee_off, ws, re, out[s])
    return out


@njit(cache=True, nogil=True)
def _work(sol_i):
    """Per-call work buffers for _eval_one (allocated once, reused for every state)."""
    n_sol = sol_i.shape[0]
    n_pts = max(1, np.max(sol_i[:, 4])) + 1
    m33 = (
        np.empty((3, 3)),
        np.empty((3, 3)),
        np.empty((3, 3)),
        np.empty((3, 3)),
        np.empty((3, 3)),
        np.empty((3, 3)),
        np.empty((3, 3)),
        np.empty((3, 3)),
        np.empty((3, 3)),
    )
    v3 = (np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(3))
    return m33, v3, np.empty((n_sol, 3)), np.empty((n_sol, 3)), np.empty((n_pts, 3)), np.empty((n_pts, 3))


@njit(cache=True, nogil=True)
def _eval_one(qs, r, geo, work, cutoff, iters, pair_row):
    """Assemble one state from the seed in r (in place) and check it.
    Returns (reason bits, eta, sigma_max, clearance); per-pair clearances go to pair_row.

    Long on purpose: the checks run in the reference's order (joint box, assembly, mode,
    W_app, eta, clearance) with early exits on a shared work area; split into functions, the
    early exits and the work area would travel through every call."""
    (
        u,
        w0,
        uxw0,
        uw0,
        v0,
        cos_a2,
        offsets,
        ee_off,
        mode_signs,
        ws,
        jbox,
        eta_thr,
        margin,
        sol_i,
        sol_f,
        pairs,
        pair_slack,
    ) = geo
    (w, v, am, ainv, j, jac_b, inv_b, re, jtj), (tmp, ee_z, f_b, delta_b, row_b, bdiag), da, db, pa, pb = work
    n_pairs = pairs.shape[0]
    n_sol = sol_i.shape[0]
    bits = 0
    for i in range(3):
        if qs[i] < jbox[0, i] or qs[i] > jbox[1, i]:
            bits |= 1  # JOINT_BOX
    if not _newton(qs, r, u, w0, uxw0, uw0, v0, cos_a2, offsets, iters, w, v, jac_b, inv_b, f_b, delta_b, row_b):
        bits |= 2  # NO_ASSEMBLY
    _w_axes(qs, u, w0, uxw0, uw0, offsets, w)
    _v_axes(r, v0, v)
    mode_ok = True
    for i in range(3):
        _cross(u[i], w[i], tmp)
        bdiag[i] = _dot(tmp, v[i])
        sgn = 1.0 if bdiag[i] > 0 else (-1.0 if bdiag[i] < 0 else 0.0)
        if sgn != mode_signs[i]:
            mode_ok = False
        _cross(w[i], v[i], tmp)
        am[i, :] = tmp
    if not mode_ok:
        bits |= 4  # WRONG_MODE
    _relative_pose(r, ee_off, ws, re, tmp)
    for i in range(3):
        if tmp[i] < ws[1, i] - 1e-12 or tmp[i] > ws[2, i] + 1e-12:
            bits |= 8  # OUTSIDE_WORKSPACE
            break
    eta, sigma = _dexterity(am, bdiag, ainv, j, jtj, False)
    if eta < eta_thr:
        bits |= 16  # SINGULAR
    clearance = np.nan
    for p in range(n_pairs):
        pair_row[p] = np.nan
    if bits == 0 and n_pairs > 0:
        for c in range(3):
            ee_z[c] = re[c, 2]
        for k in range(n_sol):
            _solid_dirs(k, sol_i, u, w, v, ee_z, da[k], db[k])
        cmin = np.inf
        for p in range(n_pairs):
            ia, ib = pairs[p, 0], pairs[p, 1]
            val = np.inf
            exact = True
            if not math.isnan(pair_slack[p]):
                dx, dy, dz = da[ib, 0], da[ib, 1], da[ib, 2]
                beta = min(_angle_to_arc(dx, dy, dz, da[ia], db[ia]), _angle_to_arc(-dx, -dy, -dz, da[ia], db[ia]))
                lb = sol_f[ia, 0] * math.sin(beta) - pair_slack[p]
                if lb >= cutoff:
                    val = max(lb, cutoff)
                    exact = False
            if exact:
                na = _solid_segments(ia, sol_i, sol_f, da[ia], db[ia], pa)
                nb = _solid_segments(ib, sol_i, sol_f, da[ib], db[ib], pb)
                best = np.inf
                for x in range(na):
                    for y in range(nb):
                        d = _seg_dist(pa[x], pa[x + 1], pb[y], pb[y + 1])
                        if d < best:
                            best = d
                val = best - sol_f[ia, 2] - sol_f[ib, 2]
            pair_row[p] = val
            if val < cmin:
                cmin = val
        clearance = cmin
        if cmin < margin:
            bits |= 32  # COLLISION
    return bits, eta, sigma, clearance


@njit(cache=True, nogil=True)
def _evaluate(q, r_seed, gf, gi, cutoff, iters):
    """Assemble (Newton from the seeds) and check a batch of states; gf, gi: the geometry."""
    geo = _geometry(gf, gi)
    n = q.shape[0]
    n_pairs = geo[15].shape[0]
    r_out = r_seed.copy()
    reasons = np.zeros(n, dtype=np.int64)
    eta = np.zeros(n)
    sigma = np.full(n, np.inf)
    clearance = np.full(n, np.nan)
    pair_c = np.full((n, n_pairs), np.nan)
    work = _work(geo[13])
    for s in range(n):
        bits, e, sg, c = _eval_one(q[s], r_out[s], geo, work, cutoff, iters, pair_c[s])
        reasons[s] = bits
        eta[s] = e
        sigma[s] = sg
        clearance[s] = c
    return r_out, reasons, eta, sigma, clearance, pair_c


@njit(cache=True, inline="always")
def _quat_z_to(z, out):
    """The shortest-arc rotation taking e_z onto the unit vector z, as (w, x, y, z) into out
    (collision.quats_z_to): a capsule is symmetric about its axis, so that is its placement."""
    r = math.hypot(z[0], z[1])  # (no underflow of the squares)
    w = 1.0 + z[2] if z[2] >= 0.0 else r * (r / (1.0 - z[2]))  # 1 + z_z, without its cancellation
    big = max(abs(w), abs(z[0]), abs(z[1]))  # scaled to its largest part first (denormals)
    if big == 0.0:  # z = -e_z: half a turn about x
        out[0], out[1], out[2], out[3] = 0.0, 1.0, 0.0, 0.0
        return
    a, b, c = w / big, -z[1] / big, z[0] / big
    n = math.sqrt(a * a + b * b + c * c)
    out[0], out[1], out[2], out[3] = a / n, b / n, c / n, 0.0


@njit(cache=True, nogil=True)
def _frames(q, r, u, w0, uxw0, uw0, v0, offsets, ee_off, sol_i, sol_f, seg_offset, needed):
    """Capsule placements of one assembled state for the solids with needed[k]: the
    quaternion taking e_z onto each capsule axis (_quat_z_to), the axis midpoint and the
    axis ends. Rows of other solids are left unset."""
    n_sol = sol_i.shape[0]
    w = np.empty((3, 3))
    v = np.empty((3, 3))
    _w_axes(q, u, w0, uxw0, uw0, offsets, w)
    _v_axes(r, v0, v)
    re = r @ ee_off
    ee_z = np.array([re[0, 2], re[1, 2], re[2, 2]])
    total = seg_offset[n_sol]
    quats = np.empty((total, 4))
    mids = np.empty((total, 3))
    ends = np.empty((total, 2, 3))
    a = np.empty(3)
    b = np.empty(3)
    pts = np.empty((max(1, np.max(sol_i[:, 4])) + 1, 3))
    for k in range(n_sol):
        if not needed[k]:
            continue
        _solid_dirs(k, sol_i, u, w, v, ee_z, a, b)
        n_seg = _solid_segments(k, sol_i, sol_f, a, b, pts)
        for j in range(n_seg):
            i = seg_offset[k] + j
            ends[i, 0] = pts[j]
            ends[i, 1] = pts[j + 1]
            z = pts[j + 1] - pts[j]
            z /= math.sqrt(_dot(z, z))
            _quat_z_to(z, quats[i])
            for c in range(3):
                mids[i, c] = 0.5 * (pts[j, c] + pts[j + 1, c])
    return quats, mids, ends


@njit(cache=True, nogil=True)
def capsule_frames(q, r, gf, gi, seg_offset, row_a, row_b, row_radii):
    """FCL placement of every capsule for one assembled state: quaternions taking e_z onto
    each capsule axis (as collision.quats_z_to) and the axis midpoints; and, for the capsule
    pairs (row_a[i], row_b[i]), this kernel's distance between them (axes less row_radii[i],
    the two capsule radii), so FCL is asked only about the ones that could matter."""
    u, w0, uxw0, uw0, v0, _, offsets, ee_off, _, _, _, _, _, sol_i, sol_f, _, _ = _geometry(gf, gi)
    needed = np.ones(sol_i.shape[0], dtype=np.bool_)
    quats, mids, ends = _frames(q, r, u, w0, uxw0, uw0, v0, offsets, ee_off, sol_i, sol_f, seg_offset, needed)
    row_dist = np.empty(row_a.shape[0])
    for n in range(row_a.shape[0]):
        ia, ib = row_a[n], row_b[n]
        row_dist[n] = _seg_dist(ends[ia, 0], ends[ia, 1], ends[ib, 0], ends[ib, 1]) - row_radii[n]
    return quats, mids, row_dist


@njit(cache=True, nogil=True)
def window_rows(
    q,
    r,
    gf,
    gi,
    seg_offset,
    seg_solid,
    row_pair,
    row_a,
    row_b,
    row_radii,
    pair_clearance,
    limit,
):
    """The capsule pair rows FCL must see at one state, with their FCL placements, in one
    call: of the checked pairs whose clearance (pair_clearance, this kernel's) is below
    limit, the rows (capsule pairs) this kernel also puts below limit; all of those pairs'
    rows if none is (a pair's clearance is its closest row's, so that cannot happen but
    by rounding). Only the solids of those pairs are placed. Returns (rows, quats, mids):
    quats/mids indexed by capsule, set for the rows' capsules. gf, gi: the geometry."""
    u, w0, uxw0, uw0, v0, _, offsets, ee_off, _, _, _, _, _, sol_i, sol_f, _, _ = _geometry(gf, gi)
    n_rows = row_pair.shape[0]
    cand = np.empty(n_rows, dtype=np.int64)
    n_cand = 0
    needed = np.zeros(sol_i.shape[0], dtype=np.bool_)
    for n in range(n_rows):
        if pair_clearance[row_pair[n]] < limit:
            cand[n_cand] = n
            n_cand += 1
            needed[seg_solid[row_a[n]]] = True
            needed[seg_solid[row_b[n]]] = True
    if n_cand == 0:
        return cand[:0], np.empty((0, 4)), np.empty((0, 3))
    quats, mids, ends = _frames(q, r, u, w0, uxw0, uw0, v0, offsets, ee_off, sol_i, sol_f, seg_offset, needed)
    near = np.empty(n_cand, dtype=np.int64)
    n_near = 0
    for c in range(n_cand):
        n = cand[c]
        ia, ib = row_a[n], row_b[n]
        if _seg_dist(ends[ia, 0], ends[ia, 1], ends[ib, 0], ends[ib, 1]) - row_radii[n] < limit:
            near[n_near] = n
            n_near += 1
    if n_near == 0:
        return cand[:n_cand], quats, mids
    return near[:n_near], quats, mids
