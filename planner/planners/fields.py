"""Distance fields over A3: its bounding box padded by one empty cell (neighbours are plain
linear-index offsets with no bounds checks) and a breadth-first search of BFS levels on it.
The grid geodesic (face neighbours) and the time field (26 neighbours) are both such fields.
"""

from __future__ import annotations

import numpy as np

from planner.aspect import Aspect
from planner.derived import load_or_make

UNREACHED = -1


def _padded_box(aspect: Aspect) -> dict[str, np.ndarray]:
    cells = np.stack(np.unravel_index(aspect.cells, aspect.shape), axis=1)
    lo = cells.min(axis=0) - 1
    shape = cells.max(axis=0) + 2 - lo
    strides = np.array([shape[1] * shape[2], shape[2], 1], dtype=np.int64)
    inside = np.zeros(int(np.prod(shape)), dtype=bool)
    inside[(cells - lo) @ strides] = True
    return {"lo": lo.astype(np.int64), "shape": shape.astype(np.int64), "inside": inside}


class PaddedBox:
    """A3's cells on its bounding box plus one empty cell on every side, as a flat mask."""

    def __init__(self, aspect: Aspect) -> None:
        self.aspect = aspect
        box = load_or_make(aspect, "padded-box", lambda: _padded_box(aspect))  # mapped from the cache
        self.lo = np.array(box["lo"])
        self.shape = tuple(int(x) for x in box["shape"])
        self.strides = np.array([self.shape[1] * self.shape[2], self.shape[2], 1], dtype=np.int64)
        self.inside = box["inside"]  # read-only

    def lin(self, q: np.ndarray) -> int | None:
        """Linear index of q's cell in the box, or None outside it."""
        idx = self.aspect.index_of(np.asarray(q)[None])[0] - self.lo
        if np.any(idx < 0) or np.any(idx >= np.array(self.shape)):
            return None
        return int(idx @ self.strides)

    def centres(self, lins: np.ndarray) -> np.ndarray:
        """Joint-space centres of box cells given by linear index."""
        ijk = np.stack(np.unravel_index(np.asarray(lins), self.shape), axis=1)
        return self.aspect.centre(ijk + self.lo)

    def bfs(self, goal: int, offsets: np.ndarray, box: np.ndarray | None = None, dtype=np.int32) -> np.ndarray:
        """BFS levels from the goal cell over A3 through `offsets`; with `box` (per offset, the
        other cells of the box the step spans, 0-padded), a step is taken only when all of
        them are in A3. Unreached cells hold UNREACHED."""
        if not self.inside[goal]:
            raise ValueError("the goal is not in A3")
        dist = np.full(self.inside.size, UNREACHED, dtype=dtype)
        dist[goal] = 0
        frontier = np.array([goal], dtype=np.int64)
        level = 0
        while len(frontier):
            level += 1
            steps = []
            for d, off in enumerate(offsets):
                ok = np.ones(len(frontier), dtype=bool)
                for b in () if box is None else box[d]:
                    if b:
                        ok &= self.inside[frontier + b]
                steps.append(frontier[ok] + off)
            # Most candidates are seen or outside: filter first, then keep each new cell once, in
            # order (np.unique over every candidate is most of a field's time; same result).
            nb = np.concatenate(steps)
            nb = nb[self.inside[nb] & (dist[nb] == UNREACHED)]
            nb.sort()
            nb = nb[np.r_[True, nb[1:] != nb[:-1]]] if len(nb) else nb
            dist[nb] = level
            frontier = nb
        return dist
