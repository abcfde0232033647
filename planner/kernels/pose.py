"""Compiled kinematics of encoder readings. What the encoder service publishes: FK from
(Q, theta_2C), then the end-effector pose, its quaternion, eta and the working mode (the
numpy reference is Kinematics.fk_theta2c, pose, rotations.matrix_to_quat, eta and modes).
What the simulated device's encoder face reads: theta_2C of a state continued to new joints
(Kinematics.fk_newton, then theta2c). tests/planner/test_kernels.py holds them equal.

The encoder service computes every reading's pose at the sensor rate: in numpy, a batch of
four readings cost about 5 ms, a quarter of a core at real-time priority, preempting the
router that carries e-stops."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from planner.kernels.linalg import _cross, _dexterity, _dot, _wrap
from planner.kernels.state import _newton, _w_axes

LEG_C = 2  # kinematics.LEG_C: the leg whose passive joint the encoder board reads


def leg_arrays(kin) -> tuple:
    """The kinematic chain's arrays the kernels below take (u, w0, u x w0, u . w0, v0,
    cos alpha2, joint offsets), contiguous."""
    arrays = (kin.u, kin.w0, kin.uxw0, kin.uw0, kin.v0, kin.cos_a2, kin.offsets)
    return tuple(np.ascontiguousarray(a, dtype=float) for a in arrays)


@njit(cache=True, inline="always")
def _rodrigues(axis, angle, vec, out):
    """Rotate vec about the unit axis by angle (rotations.rotate_about), into out."""
    c, s = math.cos(angle), math.sin(angle)
    d = axis[0] * vec[0] + axis[1] * vec[1] + axis[2] * vec[2]
    x = axis[1] * vec[2] - axis[2] * vec[1]
    y = axis[2] * vec[0] - axis[0] * vec[2]
    z = axis[0] * vec[1] - axis[1] * vec[0]
    out[0] = vec[0] * c + x * s + axis[0] * d * (1.0 - c)
    out[1] = vec[1] * c + y * s + axis[1] * d * (1.0 - c)
    out[2] = vec[2] * c + z * s + axis[2] * d * (1.0 - c)


@njit(cache=True, nogil=True)
def _rotvec_matrix(rx, ry, rz, out):
    """The exponential map of the rotation vector (rx, ry, rz) (rotations.rotvec_to_matrix)."""
    th = math.sqrt(rx * rx + ry * ry + rz * rz)
    for i in range(3):
        for k in range(3):
            out[i, k] = 1.0 if i == k else 0.0
    if th < 1e-12:
        return
    kx, ky, kz = rx / th, ry / th, rz / th
    s, c = math.sin(th), 1.0 - math.cos(th)
    kk = np.array(((0.0, -kz, ky), (kz, 0.0, -kx), (-ky, kx, 0.0)))
    for i in range(3):
        for k in range(3):
            k2 = kk[i, 0] * kk[0, k] + kk[i, 1] * kk[1, k] + kk[i, 2] * kk[2, k]
            out[i, k] += s * kk[i, k] + c * k2


@njit(cache=True, nogil=True)
def _matmul3(a, b, out):
    for i in range(3):
        for k in range(3):
            out[i, k] = a[i, 0] * b[0, k] + a[i, 1] * b[1, k] + a[i, 2] * b[2, k]


@njit(cache=True, nogil=True)
def _b_diag(q, r, u, w, v0, out):
    """The diagonal of B, (u_i x w_i) . (R v0_i): its signs are the working mode."""
    t = np.empty(3)
    v = np.empty(3)
    for i in range(3):
        for k in range(3):
            v[k] = r[k, 0] * v0[i, 0] + r[k, 1] * v0[i, 1] + r[k, 2] * v0[i, 2]
        _cross(u[i], w[i], t)
        out[i] = _dot(t, v)


@njit(cache=True, nogil=True)
def _fk_theta2c(q, theta2c, u, w0, uxw0, uw0, v0, cos_a2, offsets, theta2c_offset, want_signs, w, r):
    """Kinematics.fk_theta2c for one reading: the rotation into r; returns the residual."""
    _w_axes(q, u, w0, uxw0, uw0, offsets, w)
    vb, vc, axis, tmp = np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    _rodrigues(u[LEG_C], q[LEG_C] - offsets[LEG_C], v0[LEG_C], vb)  # base_platform_axis_c
    _rodrigues(w[LEG_C], theta2c - theta2c_offset, vb, vc)
    # r0: the least rotation taking v0_C onto vc (kinematics._align)
    a = v0[LEG_C]
    _cross(a, vc, axis)
    s = math.sqrt(_dot(axis, axis))
    ang = math.atan2(s, _dot(vc, a))
    if s > 1e-12:
        for k in range(3):
            axis[k] /= s
    else:
        e = np.array((1.0, 0.0, 0.0))
        _cross(a, e, axis)
        if math.sqrt(_dot(axis, axis)) < 1e-6:
            e = np.array((0.0, 1.0, 0.0))
            _cross(a, e, axis)
        nrm = math.sqrt(_dot(axis, axis))
        for k in range(3):
            axis[k] /= nrm
    r0 = np.empty((3, 3))
    _rotvec_matrix(axis[0] * ang, axis[1] * ang, axis[2] * ang, r0)
    # a cos(l) + b sin(l) + c = 0 for legs A and B
    ca, cb, cc = np.empty(3), np.empty(3), np.empty(3)
    x = np.empty(3)
    for k in range(3):
        for m in range(3):
            x[m] = r0[m, 0] * v0[k, 0] + r0[m, 1] * v0[k, 1] + r0[m, 2] * v0[k, 2]
        nx, nw = _dot(vc, x), _dot(vc, w[k])
        ca[k] = _dot(w[k], x) - nx * nw
        _cross(vc, x, tmp)
        cb[k] = _dot(w[k], tmp)
        cc[k] = nx * nw - cos_a2[k]
    cands = np.empty(4)
    for k in range(2):
        rho = math.hypot(ca[k], cb[k])
        ratio = -cc[k] / rho if rho != 0.0 else (math.nan if cc[k] == 0.0 else -math.copysign(math.inf, cc[k]))
        half = math.acos(min(1.0, max(-1.0, ratio))) if not math.isnan(ratio) else math.nan
        phi = math.atan2(cb[k], ca[k])
        cands[k], cands[k + 2] = phi + half, phi - half
    best, best_score = 0, math.inf
    rc, bd, about = np.empty((3, 3)), np.empty(3), np.empty((3, 3))
    for j in range(4):
        lam = cands[j]
        score = 0.0
        for k in range(2):
            score += (ca[k] * math.cos(lam) + cb[k] * math.sin(lam) + cc[k]) ** 2
        _rotvec_matrix(vc[0] * lam, vc[1] * lam, vc[2] * lam, about)
        _matmul3(about, r0, rc)
        _b_diag(q, rc, u, w, v0, bd)
        in_mode = True
        for i in range(3):
            sg = 1.0 if bd[i] > 0 else (-1.0 if bd[i] < 0 else 0.0)
            if sg != want_signs[i]:
                in_mode = False
        score += 0.0 if in_mode else 1.0
        if math.isnan(score):  # np.argmin: the first NaN wins
            best = j
            best_score = math.nan
            break
        if score < best_score:
            best, best_score = j, score
    lam = cands[best]
    for _ in range(6):  # Gauss-Newton on the two equations
        num, den = 0.0, 0.0
        for k in range(2):
            f = ca[k] * math.cos(lam) + cb[k] * math.sin(lam) + cc[k]
            df = -ca[k] * math.sin(lam) + cb[k] * math.cos(lam)
            num += df * f
            den += df * df
        lam = lam - num / (den if den > 1e-15 else 1.0)
    _rotvec_matrix(vc[0] * lam, vc[1] * lam, vc[2] * lam, rc)
    _matmul3(rc, r0, r)
    resid = 0.0
    for i in range(3):
        for k in range(3):
            x[k] = r[k, 0] * v0[i, 0] + r[k, 1] * v0[i, 1] + r[k, 2] * v0[i, 2]
        res = abs(_dot(w[i], x) - cos_a2[i])
        if math.isnan(res):
            return math.nan
        resid = max(resid, res)
    return resid


@njit(cache=True, nogil=True)
def measured_poses(q, theta2c, u, w0, uxw0, uw0, v0, cos_a2, offsets, theta2c_offset, want_signs, mode_signs, ee_off):
    """Per reading (q (N, 3), theta2c (N,)): (FK residual, ZXZ pose (N, 3), quaternion
    (w, x, y, z) (N, 4), eta, mode number (0 on a serial singularity)), in the operating mode
    whose B-diagonal signs are want_signs. Where the residual is not finite, the rest is NaN/0."""
    n = q.shape[0]
    resid = np.empty(n)
    pose = np.full((n, 3), np.nan)
    quat = np.full((n, 4), np.nan)
    eta = np.full(n, np.nan)
    mode = np.zeros(n, dtype=np.int64)
    w, r, re, am, ainv, j, jtj = (
        np.empty((3, 3)),
        np.empty((3, 3)),
        np.empty((3, 3)),
        np.empty((3, 3)),
        np.empty((3, 3)),
        np.empty((3, 3)),
        np.empty((3, 3)),
    )
    bd, v, t = np.empty(3), np.empty(3), np.empty(3)
    for s in range(n):
        resid[s] = _fk_theta2c(
            q[s], theta2c[s], u, w0, uxw0, uw0, v0, cos_a2, offsets, theta2c_offset, want_signs, w, r
        )
        if not math.isfinite(resid[s]):
            continue
        _matmul3(r, ee_off, re)  # the end-effector rotation
        pose[s, 0] = _wrap(math.atan2(re[0, 2], -re[1, 2]))
        pose[s, 1] = math.acos(min(1.0, max(-1.0, re[2, 2])))
        pose[s, 2] = _wrap(math.atan2(re[2, 0], re[2, 1]))
        qw = math.sqrt(max(0.0, 1 + re[0, 0] + re[1, 1] + re[2, 2])) / 2
        qx = math.copysign(math.sqrt(max(0.0, 1 + re[0, 0] - re[1, 1] - re[2, 2])) / 2, re[2, 1] - re[1, 2])
        qy = math.copysign(math.sqrt(max(0.0, 1 - re[0, 0] + re[1, 1] - re[2, 2])) / 2, re[0, 2] - re[2, 0])
        qz = math.copysign(math.sqrt(max(0.0, 1 - re[0, 0] - re[1, 1] + re[2, 2])) / 2, re[1, 0] - re[0, 1])
        qn = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        quat[s, 0], quat[s, 1], quat[s, 2], quat[s, 3] = qw / qn, qx / qn, qy / qn, qz / qn
        # eta = sigma_min / sigma_max of J = A^-1 B (Kinematics.dexterity), and the mode
        for i in range(3):
            for k in range(3):
                v[k] = r[k, 0] * v0[i, 0] + r[k, 1] * v0[i, 1] + r[k, 2] * v0[i, 2]
            _cross(w[i], v, t)
            am[i, :] = t
            _cross(u[i], w[i], t)
            bd[i] = _dot(t, v)
        eta[s] = _dexterity(am, bd, ainv, j, jtj, True)[0]  # published: exact near a singularity too
        for m in range(mode_signs.shape[0]):
            same = True
            for i in range(3):
                sg = 0.0 if abs(bd[i]) < 1e-9 else (1.0 if bd[i] > 0 else -1.0)
                if sg != mode_signs[m, i]:
                    same = False
            if same:
                mode[s] = m + 1
                break
    return resid, pose, quat, eta, mode


@njit(cache=True, nogil=True)
def passive_reading(q, r, u, w0, uxw0, uw0, v0, cos_a2, offsets, theta2c_offset, iters):
    """One state's platform rotation continued to the joints q from r, and the passive angle
    theta_2C it gives (Kinematics.fk_newton then Kinematics.theta2c, compiled for one state:
    the simulated device's encoder face needs it at the sensor rate, where numpy's per-call
    overhead cost a quarter of a core). Returns (converged, rotation (a new array), theta_2C);
    the rotation is r itself and theta_2C NaN when Newton did not converge."""
    out = r.copy()
    w, v, jac, inv = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    f, delta, row = np.empty(3), np.empty(3), np.empty(3)
    if not _newton(q, out, u, w0, uxw0, uw0, v0, cos_a2, offsets, iters, w, v, jac, inv, f, delta, row):
        return False, r.copy(), np.nan
    vb = np.empty(3)  # v_C at theta_2C's model zero: Rot(u_C, theta_1C) v0_C
    _rodrigues(u[LEG_C], q[LEG_C] - offsets[LEG_C], v0[LEG_C], vb)
    vc = v[LEG_C]  # R v0_C, from _newton's last evaluation at the converged rotation
    _cross(vb, vc, row)
    ang = math.atan2(_dot(row, w[LEG_C]), _dot(vb, vc))
    return True, out, theta2c_offset + _wrap(ang)
