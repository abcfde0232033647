"""Ways from a path's end into the deep cells (Aspect.deep), where a path has room for the
whole execution tube.

An end near ∂A3 cannot be joined to a deep cell by any straight segment when ∂A3 bends
around it (a notch, a ridge between two forbidden regions). Here the join is searched on
the A3 grid around the end instead: a shortest 26-connected cell path (no corner cut, as
for every grid path of the planner) through A3 cells, from the end's cell to the
nearest deep cell. Near the end the tube is narrow (planner/tube.py: it grows by `slope`
per unit of distance), so a cell may be passed where its depth in A3 holds the tube's
radius at its distance from the end (an end on ∂A3 lies in cells that are not certified,
often with none certified around them), until a deep cell is reached. The cell path is a candidate: the certifier checks it in the
tube as the whole move will have it.

The search is a wavefront over a small box of cells around the end (numpy, a few ms): no
compiled code, nothing to warm.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import distance_transform_edt

from planner.aspect import NEIGHBOUR_OFFSETS

ENTRY_REACH = 6  # cells each way around an end searched for a deep cell to enter by
DEPTH_PAD = 3  # cells read around the box for the depths (a tube is under a cell wide)
_STEP_LENGTHS = np.linalg.norm(NEIGHBOUR_OFFSETS, axis=1)


def _sub_steps(d: np.ndarray) -> list[np.ndarray]:
    """The cells a step d from a cell touches besides its two ends (d's partial steps): a step
    that cuts no corner needs every one of them."""
    axes = np.flatnonzero(d)
    out = []
    for mask in range(1, 1 << len(axes)):
        s = np.zeros(3, dtype=np.int64)
        for b, ax in enumerate(axes):
            if mask >> b & 1:
                s[ax] = d[ax]
        if np.any(s != d):
            out.append(s)
    return out


_SUB_STEPS = [_sub_steps(d) for d in NEIGHBOUR_OFFSETS]


class EntrySearch:
    """Cell paths from an end to the deep cells, on one aspect's grid (its A3 and deep masks)."""

    def __init__(self, aspect, deep_flat: np.ndarray, reach: int = ENTRY_REACH) -> None:
        self.lower, self.res, self.shape = aspect.lower, aspect.resolution, tuple(aspect.shape)
        self.a3 = aspect.mask
        self.deep = deep_flat.reshape(self.shape)
        self.reach = reach

    def paths(self, q: np.ndarray, slope: float, radius: float, tries: int = 4) -> list[np.ndarray]:
        """Up to `tries` polylines q -> cell centres -> a deep cell's centre, the shortest first
        (each to another deep cell), with collinear runs merged; none when no deep cell is
        reachable within the box. A cell may be passed when its centre's depth in A3 (the
        distance to the nearest cell outside A3, less half a cell) holds the tube there:
        min(radius, slope * its distance from q)."""
        idx0 = np.rint((q - self.lower) / self.res).astype(np.int64)
        lo = np.maximum(idx0 - self.reach - 1, 0)
        hi = np.minimum(idx0 + self.reach + 2, self.shape)
        if np.any(idx0 < lo) or np.any(idx0 >= hi):
            return []
        a3 = self.a3[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
        deep = self.deep[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
        local = tuple(idx0 - lo)
        grid = np.stack(np.meshgrid(*[np.arange(a, b) for a, b in zip(lo, hi)], indexing="ij"), axis=-1)
        dist_q = np.linalg.norm(self.lower + grid * self.res - q, axis=-1)
        ok = (a3 & (self._depth(lo, hi) >= np.minimum(radius, slope * dist_q))) | deep
        dist, parent = self._wavefront(ok, a3, local)
        reached = np.flatnonzero(deep.reshape(-1) & np.isfinite(dist.reshape(-1)))
        if not len(reached):
            return []
        order = reached[np.argsort(dist.reshape(-1)[reached], kind="stable")][:tries]
        out = []
        for lin in order:
            cells = self._back(np.unravel_index(lin, deep.shape), parent, local)
            centres = self.lower + (np.array(cells) + lo) * self.res
            out.append(_merged(np.vstack([q, centres])))
        return out

    def _depth(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Each cell's centre's distance (rad) to the nearest cell outside A3 less half a cell,
        for the cells lo..hi (the box read DEPTH_PAD cells wider, so depths up to that are exact;
        the grid's own edge counts as outside)."""
        plo, phi = lo - DEPTH_PAD, hi + DEPTH_PAD
        inner = tuple(slice(max(a, 0), min(b, n)) for a, b, n in zip(plo, phi, self.shape))
        box = np.zeros(tuple(phi - plo), dtype=bool)
        box[tuple(slice(s.start - a, s.stop - a) for s, a in zip(inner, plo))] = self.a3[inner]
        depth = (distance_transform_edt(box) - 0.5) * self.res
        return depth[DEPTH_PAD:-DEPTH_PAD, DEPTH_PAD:-DEPTH_PAD, DEPTH_PAD:-DEPTH_PAD]

    @staticmethod
    def _wavefront(ok: np.ndarray, a3: np.ndarray, start: tuple) -> tuple[np.ndarray, np.ndarray]:
        """Shortest cell-path lengths (in cells) from start over cells `ok`, by 26-connected steps
        whose partial-step cells are A3 cells; and each cell's step from its parent (index into
        NEIGHBOUR_OFFSETS, -1: none). The start's own cell need not be ok (the end may lie in a
        cell that is not an A3 cell)."""
        shape = ok.shape
        dist = np.full(shape, np.inf)
        parent = np.full(shape, -1, dtype=np.int64)
        dist[start] = 0.0
        pad = np.pad(a3, 1, constant_values=False)
        n0, n1, n2 = shape

        def shifted(a: np.ndarray, s: np.ndarray) -> np.ndarray:  # a[c - s] for every cell c (padded a)
            return a[1 - s[0] : 1 - s[0] + n0, 1 - s[1] : 1 - s[1] + n1, 1 - s[2] : 1 - s[2] + n2]

        # may[k][c]: the step NEIGHBOUR_OFFSETS[k] into c (from c - d) is allowed
        may = []
        for d, subs in zip(NEIGHBOUR_OFFSETS, _SUB_STEPS):
            m = ok.copy()
            for s in subs:  # the partial step's cell, c - d + s, is an A3 cell
                m &= shifted(pad, d - s)
            may.append(m)
        for _ in range(3 * max(shape)):  # a wave per step at most: bounded
            changed = False
            dpad = np.pad(dist, 1, constant_values=np.inf)
            for k, d in enumerate(NEIGHBOUR_OFFSETS):
                cand = shifted(dpad, d) + _STEP_LENGTHS[k]
                better = may[k] & (cand < dist - 1e-12)
                if better.any():
                    dist[better] = cand[better]
                    parent[better] = k
                    changed = True
            if not changed:
                break
        return dist, parent

    @staticmethod
    def _back(cell: tuple, parent: np.ndarray, start: tuple) -> list[np.ndarray]:
        """The cells from the start (excluded) to `cell`, following the parents back."""
        cells = []
        c = np.array(cell, dtype=np.int64)
        for _ in range(parent.size):  # bounded: a path visits a cell once
            if tuple(c) == start:
                break
            cells.append(c.copy())
            c = c - NEIGHBOUR_OFFSETS[parent[tuple(c)]]
        return cells[::-1]


def _merged(poly: np.ndarray) -> np.ndarray:
    """The polyline with the inner points of straight runs dropped (same steps in a row)."""
    if len(poly) < 3:
        return poly
    d = np.diff(poly, axis=0)
    keep = [0]
    for k in range(1, len(poly) - 1):
        if not np.allclose(d[k - 1], d[k]):
            keep.append(k)
    keep.append(len(poly) - 1)
    return poly[keep]
