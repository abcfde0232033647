"""Compiled (numba) kernels for the two hot loops: the exact per-state check and the grid screen.

They compute exactly what the numpy code in kinematics.py, validity.py and collision.py
computes (that code stays the reference, and the tests hold the two equal); they only
avoid numpy's per-call overhead, which dominates at the few hundred states a path has.
`Kernels` packs one geometry into plain arrays once.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from planner.collision import CollisionModel
from planner.validity import COLLISION, JOINT_BOX, NO_ASSEMBLY, OUTSIDE_WORKSPACE, SINGULAR, WRONG_MODE, ValidityChecker

KIND_U, KIND_W, KIND_V, KIND_EE = 0, 1, 2, 3


class Kernels:
    """One geometry as arrays, plus the calls the planner makes."""

    def __init__(self, checker: ValidityChecker, collision: CollisionModel | None = None) -> None:
        g = checker.geometry
        kin = checker.kin
        cm = collision or checker.collision
        self.checker = checker
        self.u = np.ascontiguousarray(kin.u)
        self.w0 = np.ascontiguousarray(kin.w0)
        self.uxw0 = np.ascontiguousarray(kin._uxw0)
        self.uw0 = np.ascontiguousarray(kin._uw0)
        self.v0 = np.ascontiguousarray(kin.v0)
        self.cos_a2 = np.ascontiguousarray(kin.cos_a2)
        self.offsets = np.ascontiguousarray(g.joint_offsets)
        self.ee_off = np.ascontiguousarray(kin.ee_offset)
        self.mode_signs = np.ascontiguousarray(g.mode_signs[g.operating_mode - 1])
        self.ws = np.ascontiguousarray(np.vstack([g.workspace_centre, g.workspace_lower, g.workspace_upper]))
        self.jbox = np.ascontiguousarray(np.vstack([g.joint_lower, g.joint_upper]))
        self.eta_thr = float(g.eta_threshold)
        self.margin = float(g.margin_mm)
        kinds = {"u": KIND_U, "w": KIND_W, "v": KIND_V}
        n_arcs = len(cm._arc_ends)
        n_sol = len(cm.solids)
        # Per solid: [kind_a, leg_a, kind_b, leg_b, n_segments] and [radius or from, to, capsule radius]
        sol_i = np.zeros((n_sol, 5), dtype=np.int64)
        sol_f = np.zeros((n_sol, 3))
        for k, s in enumerate(cm.solids):
            if k < n_arcs:
                e = cm._arc_ends[k]
                sol_i[k] = (kinds[e[0]], e[1], kinds[e[2]], e[3], s.n_segments)
                sol_f[k] = (cm._arc_radius[k], 0.0, s.capsule_radius)
            else:
                rad = cm.radials[k - n_arcs]
                kind, leg = (KIND_EE, 0) if rad.axis == "ee_z" else (KIND_U, "ABC".index(rad.axis[-1]))
                sol_i[k] = (kind, leg, kind, leg, -1)
                sol_f[k] = (rad.from_mm, rad.to_mm, rad.radius_mm)
        self.sol_i, self.sol_f = sol_i, sol_f
        pairs = np.array(cm.pairs, dtype=np.int64).reshape(-1, 2)
        slack = np.full(len(pairs), np.nan)
        for col, k in enumerate(cm._bounded_pairs):
            slack[k] = cm._bound_slack[col]
        self.pairs, self.pair_slack = pairs, slack
        self._geo = self.geo

    @property
    def geo(self) -> tuple:
        return (
            self.u, self.w0, self.uxw0, self.uw0, self.v0, self.cos_a2, self.offsets, self.ee_off, self.mode_signs,
            self.ws, self.jbox, self.eta_thr, self.margin, self.sol_i, self.sol_f, self.pairs, self.pair_slack,
        )  # fmt: skip

    def evaluate(self, q: np.ndarray, r_seed: np.ndarray, cutoff: float, newton_iters: int = 8):
        """Assemble (Newton from seeds) and check states: (R, reasons, eta, sigma_max, clearance, pair_clearance)."""
        q = np.ascontiguousarray(np.atleast_2d(q), dtype=float)
        r_seed = np.ascontiguousarray(np.asarray(r_seed, dtype=float).reshape(-1, 3, 3))
        return _evaluate(q, r_seed, *self._geo, float(cutoff), int(newton_iters))


# ----- small linear algebra --------------------------------------------------------------
@njit(cache=True, inline="always")
def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@njit(cache=True, inline="always")
def _cross(a, b, out):
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]


@njit(cache=True)
def _inv3(m, out):
    """Inverse of a 3x3; returns the determinant (0 when singular, out untouched)."""
    c00 = m[1, 1] * m[2, 2] - m[1, 2] * m[2, 1]
    c01 = m[1, 2] * m[2, 0] - m[1, 0] * m[2, 2]
    c02 = m[1, 0] * m[2, 1] - m[1, 1] * m[2, 0]
    det = m[0, 0] * c00 + m[0, 1] * c01 + m[0, 2] * c02
    if abs(det) <= 1e-12:
        return 0.0
    inv = 1.0 / det
    out[0, 0] = c00 * inv
    out[1, 0] = c01 * inv
    out[2, 0] = c02 * inv
    out[0, 1] = (m[0, 2] * m[2, 1] - m[0, 1] * m[2, 2]) * inv
    out[1, 1] = (m[0, 0] * m[2, 2] - m[0, 2] * m[2, 0]) * inv
    out[2, 1] = (m[0, 1] * m[2, 0] - m[0, 0] * m[2, 1]) * inv
    out[0, 2] = (m[0, 1] * m[1, 2] - m[0, 2] * m[1, 1]) * inv
    out[1, 2] = (m[0, 2] * m[1, 0] - m[0, 0] * m[1, 2]) * inv
    out[2, 2] = (m[0, 0] * m[1, 1] - m[0, 1] * m[1, 0]) * inv
    return det


@njit(cache=True)
def _expmap_left(delta, r):
    """r <- exp([delta]x) r (Rodrigues)."""
    th = math.sqrt(_dot(delta, delta))
    if th < 1e-15:
        return
    kx, ky, kz = delta[0] / th, delta[1] / th, delta[2] / th
    s, c = math.sin(th), 1.0 - math.cos(th)
    m = np.empty((3, 3))  # small; Newton runs it a few times per state
    m[0, 0] = 1.0 - c * (ky * ky + kz * kz)
    m[0, 1] = -s * kz + c * kx * ky
    m[0, 2] = s * ky + c * kx * kz
    m[1, 0] = s * kz + c * kx * ky
    m[1, 1] = 1.0 - c * (kx * kx + kz * kz)
    m[1, 2] = -s * kx + c * ky * kz
    m[2, 0] = -s * ky + c * kx * kz
    m[2, 1] = s * kx + c * ky * kz
    m[2, 2] = 1.0 - c * (kx * kx + ky * ky)
    r[:, :] = m @ r


@njit(cache=True)
def _sym3_eig_minmax(m):
    """Smallest and largest eigenvalue of a symmetric 3x3 (closed form, Smith 1961)."""
    p1 = m[0, 1] ** 2 + m[0, 2] ** 2 + m[1, 2] ** 2
    q = (m[0, 0] + m[1, 1] + m[2, 2]) / 3.0
    if p1 <= 1e-30 * max(1.0, q * q):
        e = (m[0, 0], m[1, 1], m[2, 2])
        return min(e[0], min(e[1], e[2])), max(e[0], max(e[1], e[2]))
    p2 = (m[0, 0] - q) ** 2 + (m[1, 1] - q) ** 2 + (m[2, 2] - q) ** 2 + 2.0 * p1
    p = math.sqrt(p2 / 6.0)
    b00, b11, b22 = (m[0, 0] - q) / p, (m[1, 1] - q) / p, (m[2, 2] - q) / p
    b01, b02, b12 = m[0, 1] / p, m[0, 2] / p, m[1, 2] / p
    det_b = b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02)
    r = min(1.0, max(-1.0, det_b / 2.0))
    phi = math.acos(r) / 3.0
    e_max = q + 2.0 * p * math.cos(phi)
    e_min = q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)
    return e_min, e_max


@njit(cache=True, inline="always")
def _wrap(a):
    return math.pi - ((math.pi - a) % (2 * math.pi))


# ----- geometry of one state -------------------------------------------------------------
@njit(cache=True)
def _w_axes(q, u, w0, uxw0, uw0, offsets, w):
    for i in range(3):
        th = q[i] - offsets[i]
        c, s = math.cos(th), math.sin(th)
        for k in range(3):
            w[i, k] = w0[i, k] * c + uxw0[i, k] * s + u[i, k] * uw0[i] * (1 - c)


@njit(cache=True)
def _v_axes(r, v0, v):
    for i in range(3):
        for k in range(3):
            v[i, k] = r[k, 0] * v0[i, 0] + r[k, 1] * v0[i, 1] + r[k, 2] * v0[i, 2]


@njit(cache=True)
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


@njit(cache=True)
def _seg_dist(p1, q1, p2, q2):
    """Distance between segments (Ericson, RTCD 5.1.9), as collision.segment_distance."""
    d1 = q1 - p1
    d2 = q2 - p2
    r = p1 - p2
    a = _dot(d1, d1)
    e = _dot(d2, d2)
    f = _dot(d2, r)
    c = _dot(d1, r)
    b = _dot(d1, d2)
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
    dx = r[0] + d1[0] * s - d2[0] * t
    dy = r[1] + d1[1] * s - d2[1] * t
    dz = r[2] + d1[2] * s - d2[2] * t
    return math.sqrt(dx * dx + dy * dy + dz * dz)


@njit(cache=True)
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


@njit(cache=True)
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


@njit(cache=True)
def _solid_segments(k, sol_i, sol_f, a, b):
    """Capsule axis end points of solid k from its end directions: (n, 2, 3)."""
    n = sol_i[k, 4]
    if n < 0:  # radial
        seg = np.empty((1, 2, 3))
        for c in range(3):
            seg[0, 0, c] = a[c] * sol_f[k, 0]
            seg[0, 1, c] = a[c] * sol_f[k, 1]
        return seg
    cab = min(1.0, max(-1.0, _dot(a, b)))
    ang = math.acos(cab)
    perp = np.empty(3)
    for c in range(3):
        perp[c] = b[c] - a[c] * cab
    pn = max(math.sqrt(_dot(perp, perp)), 1e-15)
    pts = np.empty((n + 1, 3))
    for j in range(n + 1):
        t = ang * j / n
        ct, st = math.cos(t), math.sin(t)
        for c in range(3):
            pts[j, c] = (a[c] * ct + perp[c] / pn * st) * sol_f[k, 0]
    seg = np.empty((n, 2, 3))
    for j in range(n):
        seg[j, 0, :] = pts[j]
        seg[j, 1, :] = pts[j + 1]
    return seg


@njit(cache=True)
def _work(n_sol):
    """Per-call work buffers for _eval_one (allocated once, reused for every state)."""
    m33 = (np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3)),
           np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3)))  # fmt: skip
    v3 = (np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(3))
    return m33, v3, np.empty((n_sol, 3)), np.empty((n_sol, 3))


@njit(cache=True)
def _eval_one(qs, r, geo, work, cutoff, iters, pair_row):
    """Assemble one state from the seed in r (in place) and check it.
    Returns (reason bits, eta, sigma_max, clearance); per-pair clearances go to pair_row."""
    u, w0, uxw0, uw0, v0, cos_a2, offsets, ee_off, mode_signs, ws, jbox, eta_thr, margin, sol_i, sol_f, pairs, pair_slack = geo
    (w, v, am, ainv, j, jac_b, inv_b, re, jtj), (tmp, ee_z, f_b, delta_b, row_b, bdiag), da, db = work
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
    for a_ in range(3):
        for c in range(3):
            re[a_, c] = r[a_, 0] * ee_off[0, c] + r[a_, 1] * ee_off[1, c] + r[a_, 2] * ee_off[2, c]
    theta = math.acos(min(1.0, max(-1.0, re[2, 2])))
    psi = _wrap(math.atan2(re[0, 2], -re[1, 2]))
    phi = _wrap(math.atan2(re[2, 0], re[2, 1]))
    pose = (psi, theta, phi)
    for i in range(3):
        pr = _wrap(pose[i] - ws[0, i])
        if pr < ws[1, i] - 1e-12 or pr > ws[2, i] + 1e-12:
            bits |= 8  # OUTSIDE_WORKSPACE
            break
    eta = 0.0
    sigma = np.inf
    det = _inv3(am, ainv)
    if det != 0.0 and abs(bdiag[0]) > 1e-9 and abs(bdiag[1]) > 1e-9 and abs(bdiag[2]) > 1e-9:
        for a_ in range(3):
            for c in range(3):
                j[a_, c] = ainv[a_, c] * bdiag[c]
        # Singular values of J from the eigenvalues of J^T J (ascending).
        for a_ in range(3):
            for c in range(3):
                jtj[a_, c] = j[0, a_] * j[0, c] + j[1, a_] * j[1, c] + j[2, a_] * j[2, c]
        e_min, e_max = _sym3_eig_minmax(jtj)
        smax = math.sqrt(max(e_max, 0.0))
        smin = math.sqrt(max(e_min, 0.0))
        eta = smin / smax if smax > 0 else 0.0
        sigma = smax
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
                sa = _solid_segments(ia, sol_i, sol_f, da[ia], db[ia])
                sb = _solid_segments(ib, sol_i, sol_f, da[ib], db[ib])
                best = np.inf
                for x in range(sa.shape[0]):
                    for y in range(sb.shape[0]):
                        d = _seg_dist(sa[x, 0], sa[x, 1], sb[y, 0], sb[y, 1])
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


@njit(cache=True)
def _evaluate(
    q,
    r_seed,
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
    cutoff,
    iters,
):
    geo = (u, w0, uxw0, uw0, v0, cos_a2, offsets, ee_off, mode_signs, ws, jbox, eta_thr, margin, sol_i, sol_f, pairs, pair_slack)
    n = q.shape[0]
    n_pairs = geo[15].shape[0]
    r_out = r_seed.copy()
    reasons = np.zeros(n, dtype=np.int64)
    eta = np.zeros(n)
    sigma = np.full(n, np.inf)
    clearance = np.full(n, np.nan)
    pair_c = np.full((n, n_pairs), np.nan)
    work = _work(geo[13].shape[0])
    for s in range(n):
        bits, e, sg, c = _eval_one(q[s], r_out[s], geo, work, cutoff, iters, pair_c[s])
        reasons[s] = bits
        eta[s] = e
        sigma[s] = sg
        clearance[s] = c
    return r_out, reasons, eta, sigma, clearance, pair_c


@njit(cache=True)
def _rot_angle(ra, rb):
    """Angle of rb ra^T."""
    tr = 0.0
    for i in range(3):
        for k in range(3):
            tr += rb[i, k] * ra[i, k]
    return math.acos(min(1.0, max(-1.0, (tr - 1.0) / 2.0)))


@njit(cache=True)
def _grow(a, n):
    """A copy of a with twice the rows, the first n kept (the sample pool is append-only)."""
    out = np.empty((2 * a.shape[0],) + a.shape[1:])
    out[:n] = a[:n]
    return out


@njit(cache=True)
def _record(m, pq, pr, pe, ps, pc, geo, work, cutoff, iters, row, best_row, q_min, r_min, min_clear):
    """Check pool sample m (seed in pr[m]) and store its numbers; track the closest sample.
    Returns (reason bits, the minimum clearance so far)."""
    bits, e, sg, c = _eval_one(pq[m], pr[m], geo, work, cutoff, iters, row)
    if bits != 0:
        return bits, min_clear
    pe[m], ps[m], pc[m] = e, sg, c
    if c < min_clear:
        min_clear = c
        q_min[:] = pq[m]
        r_min[:, :] = pr[m]
        best_row[:] = row
    return 0, min_clear


@njit(cache=True)
def certify_path(
    q0,
    r0,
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
    cutoff,
    iters,
    r_max,
    sigma_safety,
    eta_near,
    eta_fine,
    min_step,
    max_samples,
):
    """Adaptive exact certification of a sampled path (see certify.py for the bound).

    q0, r0: initial samples (waypoints included) and their seeds. Returns
    (status, bits, fail_q, n_samples, max_h, min_eta, min_clear, continuous, max_sigma,
    q_min, r_min, pairs_min) with status 0 ok, 1 invalid sample, 2 not certifiable below
    min_step (3: rotation step), 4 sample budget exhausted."""
    geo = (u, w0, uxw0, uw0, v0, cos_a2, offsets, ee_off, mode_signs, ws, jbox, eta_thr, margin, sol_i, sol_f, pairs, pair_slack)
    margin = geo[12]
    n_pairs = geo[15].shape[0]
    cap = max(4 * q0.shape[0], 64)
    pq = np.empty((cap, 3))
    pr = np.empty((cap, 3, 3))
    pe = np.empty(cap)
    ps = np.empty(cap)
    pc = np.empty(cap)
    row = np.empty(n_pairs)
    best_row = np.full(n_pairs, np.inf)
    work = _work(geo[13].shape[0])
    fail_q = np.zeros(3)
    q_min = np.zeros(3)
    r_min = np.eye(3)
    min_clear = np.inf
    n = 0
    for k in range(q0.shape[0]):
        pq[n] = q0[k]
        pr[n] = r0[k]
        bits, min_clear = _record(n, pq, pr, pe, ps, pc, geo, work, cutoff, iters, row, best_row, q_min, r_min, min_clear)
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
        h = math.sqrt((pq[b, 0] - pq[a, 0]) ** 2 + (pq[b, 1] - pq[a, 1]) ** 2 + (pq[b, 2] - pq[a, 2]) ** 2)
        s_j = sigma_safety * max(ps[a], ps[b])
        rate = 4.0 * r_max * max(1.0, s_j)
        slack = pc[a] + pc[b] - rate * h
        rot = _rot_angle(pr[a], pr[b])
        # Split when the bound fails, when the rotation step exceeds what J allows, near a
        # singularity (fine steps), or when sigma_max differs by > 10 % between the ends
        # (then J may vary inside by more than the 1.25 safety factor covers).
        split = slack < margin or rot > s_j * h + 1e-9 or (min(pe[a], pe[b]) < eta_near and h > eta_fine)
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
            pq, pr, pe, ps, pc = _grow(pq, n), _grow(pr, n), _grow(pe, n), _grow(ps, n), _grow(pc, n)
        if top + 2 > stack.shape[0]:
            st2 = np.empty((2 * stack.shape[0], 2), dtype=np.int64)
            st2[:top] = stack[:top]
            stack = st2
        m = n
        for c in range(3):
            pq[m, c] = 0.5 * (pq[a, c] + pq[b, c])
        pr[m] = pr[a]  # continuation: seeded by the left neighbour's exact rotation
        bits, min_clear = _record(m, pq, pr, pe, ps, pc, geo, work, cutoff, iters, row, best_row, q_min, r_min, min_clear)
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


# The kernel hard-codes the reason bits; keep them equal to validity.py's.
assert (JOINT_BOX, NO_ASSEMBLY, WRONG_MODE, OUTSIDE_WORKSPACE, SINGULAR, COLLISION) == (1, 2, 4, 8, 16, 32)


# ----- grid screen -------------------------------------------------------------------------
@njit(cache=True)
def _inside(flat, origin, inv_res, hi, strides, x, y, z):
    i0 = int(round((x - origin[0]) * inv_res))
    i1 = int(round((y - origin[1]) * inv_res))
    i2 = int(round((z - origin[2]) * inv_res))
    i0 = min(max(i0, 0), hi[0])
    i1 = min(max(i1, 0), hi[1])
    i2 = min(max(i2, 0), hi[2])
    return flat[i0 * strides[0] + i1 * strides[1] + i2 * strides[2]]


point_inside = _inside


@njit(cache=True)
def _polyline_inside(flat, origin, inv_res, hi, strides, wp, spacing, coarse):
    """All points of the polyline at <= spacing inside A3; stride-`coarse` points first."""
    k = wp.shape[0]
    for i in range(k):
        if not _inside(flat, origin, inv_res, hi, strides, wp[i, 0], wp[i, 1], wp[i, 2]):
            return False
    for phase in range(2):
        for s in range(k - 1):
            a = wp[s]
            b = wp[s + 1]
            length = math.sqrt((b[0] - a[0]) ** 2 + (b[1] - a[1]) ** 2 + (b[2] - a[2]) ** 2)
            m = max(1, int(math.ceil(length / spacing)))
            for t_i in range(1, m):
                if (t_i % coarse == 0) != (phase == 0):
                    continue
                t = t_i / m
                if not _inside(
                    flat,
                    origin,
                    inv_res,
                    hi,
                    strides,
                    a[0] + t * (b[0] - a[0]),
                    a[1] + t * (b[1] - a[1]),
                    a[2] + t * (b[2] - a[2]),
                ):
                    return False
    return True


@njit(cache=True)
def first_inside(flat, origin, inv_res, hi, strides, wps, spacing, coarse):
    """Index of the first polyline (candidates come cheapest first) fully inside A3, or -1."""
    for c in range(wps.shape[0]):
        if _polyline_inside(flat, origin, inv_res, hi, strides, wps[c], spacing, coarse):
            return c
    return -1


@njit(cache=True)
def all_inside(flat, origin, inv_res, hi, strides, wps, spacing, coarse):
    out = np.zeros(wps.shape[0], dtype=np.bool_)
    for c in range(wps.shape[0]):
        out[c] = _polyline_inside(flat, origin, inv_res, hi, strides, wps[c], spacing, coarse)
    return out


@njit(cache=True)
def first_template(flat, origin, inv_res, hi, strides, q0, qf, e1, e2, coef, spacing, coarse):
    """first_inside for the cis/trans family generated on the fly (no arrays per candidate).

    coef rows are (c1, c2, trans) sorted by path length: Q1 = Q0 + d/3 + L*(c1 e1 + c2 e2),
    Q2 = Q0 + 2d/3 +/- L*(c1 e1 + c2 e2). Returns the first feasible row, or -1."""
    d = qf - q0
    length = math.sqrt(_dot(d, d))
    wp = np.empty((4, 3))
    wp[0, :] = q0
    wp[3, :] = qf
    for c in range(coef.shape[0]):
        sign = -1.0 if coef[c, 2] > 0.5 else 1.0
        for k in range(3):
            h = length * (coef[c, 0] * e1[k] + coef[c, 1] * e2[k])
            wp[1, k] = q0[k] + d[k] / 3.0 + h
            wp[2, k] = q0[k] + 2.0 * d[k] / 3.0 + sign * h
        if _polyline_inside(flat, origin, inv_res, hi, strides, wp, spacing, coarse):
            return c
    return -1


@njit(cache=True)
def grid_seeds(q, lower, inv_res, shape, cells, quats, neighbours):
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
            pos = np.searchsorted(cells, lin)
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


@njit(cache=True)
def capsule_frames(
    q,
    r,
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
    seg_offset,
):
    """FCL placement of every capsule for one assembled state: rotations taking e_z onto each
    capsule axis (as collision._rotations_z_to) and the axis midpoints."""
    n_sol = sol_i.shape[0]
    w = np.empty((3, 3))
    v = np.empty((3, 3))
    _w_axes(q, u, w0, uxw0, uw0, offsets, w)
    _v_axes(r, v0, v)
    re = r @ ee_off
    ee_z = np.array([re[0, 2], re[1, 2], re[2, 2]])
    total = seg_offset[n_sol]
    rots = np.empty((total, 3, 3))
    mids = np.empty((total, 3))
    a = np.empty(3)
    b = np.empty(3)
    x = np.empty(3)
    y = np.empty(3)
    for k in range(n_sol):
        _solid_dirs(k, sol_i, u, w, v, ee_z, a, b)
        seg = _solid_segments(k, sol_i, sol_f, a, b)
        for j in range(seg.shape[0]):
            i = seg_offset[k] + j
            z = seg[j, 1] - seg[j, 0]
            z /= math.sqrt(_dot(z, z))
            hx, hy, hz = (1.0, 0.0, 0.0) if abs(z[0]) < 0.9 else (0.0, 1.0, 0.0)
            x[0] = hy * z[2] - hz * z[1]
            x[1] = hz * z[0] - hx * z[2]
            x[2] = hx * z[1] - hy * z[0]
            x /= math.sqrt(_dot(x, x))
            _cross(z, x, y)
            for c in range(3):
                rots[i, c, 0] = x[c]
                rots[i, c, 1] = y[c]
                rots[i, c, 2] = z[c]
                mids[i, c] = 0.5 * (seg[j, 0, c] + seg[j, 1, c])
    return rots, mids


@njit(cache=True)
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
