"""Small fixed-size linear algebra for the compiled kernels (3-vectors, 3x3 matrices)."""

from __future__ import annotations

import math

from numba import njit


@njit(cache=True, inline="always")
def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@njit(cache=True, inline="always")
def _cross(a, b, out):
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]


@njit(cache=True, inline="always")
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


@njit(cache=True, inline="always")
def _dexterity(am, bdiag, ainv, j, jtj, precise):
    """(eta, sigma_max) of J = A^-1 diag(B) (Kinematics.dexterity: eta = sigma_min /
    sigma_max), J written into j; (0, inf) where A is singular or some B_ii is 0 (a serial
    singularity), j then untouched. ainv, jtj: work.

    sigma_max comes from the largest eigenvalue of J^T J. sigma_min from its smallest is
    right only to about sqrt(eps) * sigma_max: ample at the checker's threshold (eta >= 0.02),
    not for a published eta near a singularity (5.4e-6 where SVD gives 3.2e-6). `precise`
    takes it from the largest eigenvalue of J^-T J^-1 instead (J^-1 = diag(B)^-1 A), exact
    to rounding at every eta."""
    if _inv3(am, ainv) == 0.0 or abs(bdiag[0]) <= 1e-9 or abs(bdiag[1]) <= 1e-9 or abs(bdiag[2]) <= 1e-9:
        return 0.0, math.inf
    for a in range(3):
        for c in range(3):
            j[a, c] = ainv[a, c] * bdiag[c]
    for a in range(3):
        for c in range(3):
            jtj[a, c] = j[0, a] * j[0, c] + j[1, a] * j[1, c] + j[2, a] * j[2, c]
    e_min, e_max = _sym3_eig_minmax(jtj)
    smax = math.sqrt(max(e_max, 0.0))
    if smax <= 0:
        return 0.0, smax
    if not precise:
        return math.sqrt(max(e_min, 0.0)) / smax, smax
    for a in range(3):  # J^-T J^-1, with (J^-1)[i, c] = A[i, c] / B_ii
        for c in range(3):
            jtj[a, c] = (
                am[0, a] * am[0, c] / bdiag[0] ** 2
                + am[1, a] * am[1, c] / bdiag[1] ** 2
                + am[2, a] * am[2, c] / bdiag[2] ** 2
            )
    inv_max = _sym3_eig_minmax(jtj)[1]
    return (1.0 / math.sqrt(inv_max) / smax if inv_max > 0 else 0.0), smax


@njit(cache=True, inline="always")
def _expmap_left(delta, r):
    """r <- exp([delta]x) r (Rodrigues)."""
    th = math.sqrt(_dot(delta, delta))
    if th < 1e-15:
        return
    kx, ky, kz = delta[0] / th, delta[1] / th, delta[2] / th
    s, c = math.sin(th), 1.0 - math.cos(th)
    # In scalars: a 3x3 `@` in numba is a BLAS call and an allocation, most of a Newton step.
    m00, m01, m02 = 1.0 - c * (ky * ky + kz * kz), -s * kz + c * kx * ky, s * ky + c * kx * kz
    m10, m11, m12 = s * kz + c * kx * ky, 1.0 - c * (kx * kx + kz * kz), -s * kx + c * ky * kz
    m20, m21, m22 = -s * ky + c * kx * kz, s * kx + c * ky * kz, 1.0 - c * (kx * kx + ky * ky)
    for j in range(3):
        r0, r1, r2 = r[0, j], r[1, j], r[2, j]
        r[0, j] = m00 * r0 + m01 * r1 + m02 * r2
        r[1, j] = m10 * r0 + m11 * r1 + m12 * r2
        r[2, j] = m20 * r0 + m21 * r1 + m22 * r2


@njit(cache=True, inline="always")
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
