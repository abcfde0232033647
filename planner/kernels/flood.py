"""The aspect's flood fill, compiled part: the next breadth-first wavefront (planner/aspect.py
checks each wavefront's cells, in parallel threads, with the exact check)."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def next_wave(frontier, seen, shape, lower, res):
    """The unseen face neighbours of the frontier's cells (linear indices), each marked seen
    and given the first frontier cell that reached it as its parent (the breadth-first
    order, so continuation seeds do not depend on how the checks are split). Returns
    (cells, parents as frontier positions, cell centres)."""
    s1, s2 = shape[1] * shape[2], shape[2]
    cand = np.empty(6 * frontier.shape[0], dtype=np.int64)
    parent = np.empty(6 * frontier.shape[0], dtype=np.int64)
    m = 0
    for h in range(frontier.shape[0]):
        lin = frontier[h]
        i, rem = lin // s1, lin % s1
        j, k = rem // s2, rem % s2
        for f in range(6):
            ni, nj, nk = i, j, k
            if f == 0:
                ni += 1
            elif f == 1:
                ni -= 1
            elif f == 2:
                nj += 1
            elif f == 3:
                nj -= 1
            elif f == 4:
                nk += 1
            else:
                nk -= 1
            if ni < 0 or nj < 0 or nk < 0 or ni >= shape[0] or nj >= shape[1] or nk >= shape[2]:
                continue
            nl = ni * s1 + nj * s2 + nk
            if seen[nl]:
                continue
            seen[nl] = True
            cand[m] = nl
            parent[m] = h
            m += 1
    q = np.empty((m, 3))
    for x in range(m):
        lin = cand[x]
        i, rem = lin // s1, lin % s1
        q[x, 0], q[x, 1], q[x, 2] = lower[0] + i * res, lower[1] + (rem // s2) * res, lower[2] + (rem % s2) * res
    return cand[:m], parent[:m], q


@njit(cache=True, nogil=True)
def descend(dist, offsets, start):
    """A shortest cell path down a BFS distance field (linear indices, start first, the goal
    last): from each cell, the first neighbour through `offsets` one level lower. The field
    is a BFS's, so such a neighbour always exists until level 0."""
    d = dist[start]
    path = np.empty(d + 1, dtype=np.int64)
    path[0] = start
    lin = start
    for level in range(d - 1, -1, -1):
        for o in range(offsets.shape[0]):
            nb = lin + offsets[o]
            if dist[nb] == level:
                lin = nb
                break
        path[d - level] = lin
    return path
