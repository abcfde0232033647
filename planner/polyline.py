"""Polylines in joint space: their lengths, and a point's distance to them (the planner's
path lengths, the tube's construction, the certifier's and the monitor's nearest segment)."""

from __future__ import annotations

import math

import numpy as np


def path_lengths(wp: np.ndarray) -> tuple[float, float]:
    """(L2, L-inf) length of a polyline. In plain Python over its few waypoints: numpy's
    per-call overhead made this a tenth of a direct plan's time (numpy for long ones)."""
    wp = np.asarray(wp, dtype=float)
    if len(wp) > 8:
        d = np.diff(wp, axis=0)
        return float(np.linalg.norm(d, axis=1).sum()), float(np.abs(d).max(axis=1).sum())
    rows = wp.tolist()
    l2 = linf = 0.0
    for a, b in zip(rows, rows[1:]):
        d0, d1, d2 = abs(b[0] - a[0]), abs(b[1] - a[1]), abs(b[2] - a[2])
        l2 += math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        linf += max(d0, d1, d2)
    return l2, linf


def nearest_segment(q: np.ndarray, wp: np.ndarray) -> tuple[int, float]:
    """The segment of the polyline wp (k: from wp[k] to wp[k + 1]) nearest to q, and q's L2
    distance to it; a polyline of one point: that point's distance (k = 0)."""
    if len(wp) == 1:
        return 0, float(np.linalg.norm(q - wp[0]))
    a, d = wp[:-1], np.diff(wp, axis=0)
    t = np.clip(np.einsum("ij,ij->i", q - a, d) / np.maximum(np.einsum("ij,ij->i", d, d), 1e-300), 0.0, 1.0)
    dist = np.linalg.norm(a + t[:, None] * d - q, axis=1)
    k = int(np.argmin(dist))
    return k, float(dist[k])


def distance_to_polyline(q: np.ndarray, wp: np.ndarray) -> float:
    """q's L2 distance to the polyline wp."""
    return nearest_segment(q, wp)[1]


def segment_distance(a: np.ndarray, b: np.ndarray, p: np.ndarray) -> float:
    """p's L2 distance to the segment from a to b."""
    d = b - a
    L2 = float(d @ d)
    t = 0.0 if L2 == 0 else min(1.0, max(0.0, float((p - a) @ d) / L2))
    return float(np.linalg.norm(a + t * d - p))
