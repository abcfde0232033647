"""The grid screen: a set of grid cells as a blocked bit screen (one 64-bit word per
4x4x4 block), which the compiled searches and certifier test states, segments and whole
polylines against; made once per grid (planner/derived.py)."""

from __future__ import annotations

import numpy as np

from planner.aspect import Aspect

# Polylines are checked at points <= 0.7 cell apart, every 8th point first.
CHECK_SPACING_CELLS = 0.7
COARSE_STRIDE = 8

SCREEN_BLOCK = 4  # cells per block edge of the grid screen: a block's 64 cells are one word


def _bit_of(idx: np.ndarray) -> np.ndarray:
    """A cell's bit in its block's word (box coordinates, (..., 3)), as kernels.grid.bit_set."""
    b = SCREEN_BLOCK
    return ((idx[..., 0] % b) << 4) | ((idx[..., 1] % b) << 2) | (idx[..., 2] % b)


def _screen_words(aspect: Aspect, lins: np.ndarray) -> dict[str, np.ndarray]:
    """A screen's bits. The screen is the cells' bounding box plus one empty cell on every
    face (points outside are clamped onto that padding, never in A3, instead of being
    bounds-checked), stored as bits in blocks of 4 x 4 x 4 cells, one int64 word a block: a
    couple of MB for A3 at 1 deg instead of 47 MB of bytes, so a search finds its cells in
    the CPU caches."""
    ijk = np.stack(np.unravel_index(lins, aspect.shape), axis=1).astype(np.int64)
    lo = ijk.min(axis=0) - 1 if len(ijk) else np.zeros(3, dtype=np.int64)
    n_box = ijk.max(axis=0) + 2 - lo if len(ijk) else np.ones(3, dtype=np.int64)  # cells a side, padding in
    n_blocks = -(-n_box // SCREEN_BLOCK)
    strides = np.array([n_blocks[1] * n_blocks[2], n_blocks[2], 1], dtype=np.int64)
    words = np.zeros(int(np.prod(n_blocks)), dtype=np.uint64)
    rel = ijk - lo
    np.bitwise_or.at(
        words, (rel // SCREEN_BLOCK) @ strides, np.left_shift(np.uint64(1), _bit_of(rel).astype(np.uint64))
    )
    return {"lo": lo, "strides": strides, "words": words.view(np.int64), "hi": (n_box - 1).astype(np.int64)}


class GridScreen:
    """Vectorised segment checks against the aspect grid (the fast, approximate check)."""

    def __init__(
        self, aspect: Aspect, mask: np.ndarray | None = None, cells=None, name: str | None = None, depends: tuple = ()
    ) -> None:
        """`mask` (the aspect's shape) or `cells` (linear indices of the aspect's grid, or a
        function giving them) screen against a subset of A3 instead, e.g. A3 less its boundary
        layer. A `name`d screen is made once per grid and memory-mapped (planner/derived.py);
        `depends` names what else than the grid's cells its cells follow from."""
        from planner import kernels
        from planner.derived import load_or_make

        self.kernels = kernels
        self.aspect = aspect

        def lins() -> np.ndarray:
            if callable(cells):
                return cells()
            return cells if cells is not None else aspect.cells if mask is None else np.flatnonzero(mask)

        if name is None:
            arrays = _screen_words(aspect, lins())
        else:
            arrays = load_or_make(
                aspect, f"screen-{name}", lambda: _screen_words(aspect, lins()), SCREEN_BLOCK, *depends
            )
        self.lo = np.array(arrays["lo"])  # the box's cell 0 in the aspect's grid coordinates
        self.strides = np.array(arrays["strides"])  # per block
        self.flat = arrays["words"]  # (int64 words: numba mixes uint64 and int64 into floats)
        self.n_blocks = len(self.flat)
        self.hi = np.array(arrays["hi"])  # the far padding cell, per axis
        self.inv_res = 1.0 / aspect.resolution
        self.origin = aspect.lower + self.lo * aspect.resolution  # centre of box cell 0
        self.args = (
            self.flat,
            np.ascontiguousarray(self.origin),
            float(self.inv_res),
            self.hi,
            self.strides,
        )  # the kernels'
        self._spacing = CHECK_SPACING_CELLS * aspect.resolution

    def blocks_of(self, lins: np.ndarray) -> np.ndarray:
        """The block (word) index of cells of the aspect's grid that are in the screen."""
        ijk = np.stack(np.unravel_index(lins, self.aspect.shape), axis=1) - self.lo
        return (ijk // SCREEN_BLOCK) @ self.strides

    def inside(self, pts: np.ndarray) -> np.ndarray:
        idx = np.rint((np.asarray(pts, dtype=float) - self.origin) * self.inv_res).astype(np.int64)
        np.clip(idx, 0, self.hi, out=idx)
        words = self.flat[(idx // SCREEN_BLOCK) @ self.strides]
        return ((words >> _bit_of(idx)) & 1).astype(bool)

    def point_inside(self, x: float, y: float, z: float) -> bool:
        """One state, compiled: the sampling planner's validity callback."""
        return bool(self.kernels.point_inside(*self.args, x, y, z))

    def paths_inside(self, wps: np.ndarray) -> np.ndarray:
        """For polylines (M, K, 3): whether every point at <= 0.7 cell spacing is inside A3."""
        wps = np.ascontiguousarray(wps, dtype=float)
        return self.kernels.all_inside(*self.args, wps, self._spacing, COARSE_STRIDE)

    def first_inside(self, wps: np.ndarray) -> int | None:
        """Index of the first polyline (they come cheapest first) fully inside A3.

        Compiled: each candidate is dropped at its first point outside A3, points every
        COARSE_STRIDE-th first, so infeasible candidates cost a handful of lookups."""
        k = self.kernels.first_inside(*self.args, np.ascontiguousarray(wps, dtype=float), self._spacing, COARSE_STRIDE)
        return None if k < 0 else int(k)

    def shortcut(self, pts: np.ndarray, reach: int) -> np.ndarray:
        """Indices of a greedy any-angle shortening of a point path inside the screen (from
        each kept point, the farthest of the next `reach` a straight segment reaches)."""
        return self.kernels.shortcut_indices(
            *self.args, np.ascontiguousarray(pts, dtype=float), int(reach), self._spacing, COARSE_STRIDE
        )

    def template_feasible(
        self, q0: np.ndarray, qf: np.ndarray, e1: np.ndarray, e2: np.ndarray, coef: np.ndarray, limit: int
    ) -> np.ndarray:
        """The first `limit` feasible rows of the template (as template_search's rows), in order."""
        return self.kernels.template_feasible(
            *self.args, q0, qf, e1, e2, coef, int(limit), self._spacing, COARSE_STRIDE
        )

    def template_search(
        self,
        q0: np.ndarray,
        qf: np.ndarray,
        e1: np.ndarray,
        e2: np.ndarray,
        coef: np.ndarray,
        params: np.ndarray,
        step: float,
        refine: int,
    ) -> tuple[int, float, float, np.ndarray] | None:
        """The heuristic's grid search over its query-independent candidate template, compiled
        whole: row k of `coef` = (c1, c2, trans) is the 4-point path with offset
        h = |qf - q0| (c1 e1 + c2 e2), rows cheapest first; the first feasible row's deviation
        is then refined (kernels.template_search). (row, delta, length, waypoints (4, 3)), or
        None."""
        out = np.empty((4, 3))
        k, delta, length = self.kernels.template_search(
            *self.args, q0, qf, e1, e2, coef, params, float(step), int(refine), self._spacing, COARSE_STRIDE, out
        )
        return None if k < 0 else (int(k), float(delta), float(length), out)
