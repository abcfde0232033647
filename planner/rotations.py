"""Rotation helpers, batched over a leading axis: ZXZ Euler angles, Rodrigues, quaternions."""

from __future__ import annotations

import numpy as np


def wrap_pi(a: np.ndarray) -> np.ndarray:
    """Wrap angles to (-pi, pi]."""
    a = np.asarray(a, dtype=float)
    return np.pi - np.mod(np.pi - a, 2 * np.pi)


def rot_z(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def rot_x(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def zxz_to_matrix(p: np.ndarray) -> np.ndarray:
    """R = Rz(psi) Rx(theta) Rz(phi) for p = (..., 3) in radians (paper 2.1)."""
    p = np.asarray(p, dtype=float)
    return rot_z(p[..., 0]) @ rot_x(p[..., 1]) @ rot_z(p[..., 2])


def matrix_to_zxz(r: np.ndarray) -> np.ndarray:
    """Inverse of zxz_to_matrix with theta in [0, pi]; psi, phi in (-pi, pi]."""
    r = np.asarray(r, dtype=float)
    theta = np.arccos(np.clip(r[..., 2, 2], -1.0, 1.0))
    psi = np.arctan2(r[..., 0, 2], -r[..., 1, 2])
    phi = np.arctan2(r[..., 2, 0], r[..., 2, 1])
    return np.stack([wrap_pi(psi), theta, wrap_pi(phi)], -1)


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the last axis; cheaper than np.cross on small batches."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def skew(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2)


def rotate_about(axis: np.ndarray, angle: np.ndarray, vec: np.ndarray) -> np.ndarray:
    """Rodrigues: rotate `vec` about unit `axis` by `angle` (all broadcast over leading axes)."""
    c = np.cos(angle)[..., None]
    s = np.sin(angle)[..., None]
    dot = np.sum(axis * vec, axis=-1, keepdims=True)
    return vec * c + cross(np.broadcast_to(axis, vec.shape), vec) * s + axis * dot * (1.0 - c)


def rotvec_to_matrix(rv: np.ndarray) -> np.ndarray:
    """Exponential map so(3) -> SO(3), batched."""
    rv = np.asarray(rv, dtype=float)
    th = np.linalg.norm(rv, axis=-1)
    small = th < 1e-12
    th_safe = np.where(small, 1.0, th)
    k = skew(rv / th_safe[..., None])
    s = np.where(small, 0.0, np.sin(th))[..., None, None]
    c = np.where(small, 0.0, 1.0 - np.cos(th))[..., None, None]
    eye = np.broadcast_to(np.eye(3), k.shape)
    return eye + s * k + c * (k @ k)


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) to unit quaternions (..., 4) as (w, x, y, z), w >= 0."""
    r = np.asarray(r, dtype=float)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    qw = np.sqrt(np.maximum(0.0, 1 + m00 + m11 + m22)) / 2
    qx = np.sqrt(np.maximum(0.0, 1 + m00 - m11 - m22)) / 2
    qy = np.sqrt(np.maximum(0.0, 1 - m00 + m11 - m22)) / 2
    qz = np.sqrt(np.maximum(0.0, 1 - m00 - m11 + m22)) / 2
    qx = np.copysign(qx, r[..., 2, 1] - r[..., 1, 2])
    qy = np.copysign(qy, r[..., 0, 2] - r[..., 2, 0])
    qz = np.copysign(qz, r[..., 1, 0] - r[..., 0, 1])
    q = np.stack([qw, qx, qy, qz], -1)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def rotation_angle(r: np.ndarray) -> np.ndarray:
    """Angle of each rotation (distance to identity), radians."""
    tr = np.trace(r, axis1=-2, axis2=-1)
    return np.arccos(np.clip((tr - 1) / 2, -1.0, 1.0))
