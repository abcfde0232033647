"""Least-time grid paths between two arbitrary A3 cells: A* in a corridor found on a coarse grid.

The time field answers resets (goal Q_C) by descent; any other goal needs a search. Plain A*
on the 26-connected A3 grid (1.6 M cells in a 15.6 M-cell box) floods every cell of a notch
the Chebyshev heuristic points into: 60-270 ms for the hard Ex2 pairs. So the search is
hierarchical:

1. the grid is cut into FACTOR^3-cell blocks, and each block's A3 cells into the parts that
   are connected inside the block (by the same steps); these parts, joined where a step
   leads from one to another, are a graph of about 31 k nodes, searched first and cheaply.
   (A block merely "open" when any of its cells is in A3 joins parts of A3 that do not
   meet: for 145 of 380 Ex2 pairs no fine path followed such a route);
2. the fine search, the same A* and metric, may only enter the blocks on that route and
   their face and edge neighbours (the corridor), which holds the least-time path wherever
   the route follows it; the weighted A* (WEIGHT) bounds the path to 5 % of the least time
   inside the corridor, and the corridor's own block distances to the goal sharpen its
   heuristic;
3. a fine path then always exists inside the corridor (each part is connected in its block
   and each graph edge is a step); should the search still find none within its budget,
   it runs on the whole grid.

Every step of the fine path is an A3 step that cuts no corner (as for the time field's
planning field), so the grid path is as safe as a descent path; the pipeline certifies it.
"""

from __future__ import annotations

import math
import threading

import numpy as np
from numba import njit

from planner.aspect import NEIGHBOUR_OFFSETS
from planner.derived import load_or_make
from planner.planners.fields import PaddedBox

FACTOR = 4  # fine cells per coarse block edge
HEAP_CAP = 1 << 20  # open-list entries per search (a corridor search pushes tens of thousands)


@njit(cache=True)
def _heap_push(keys, nodes, size, key, node):
    i = size
    keys[i], nodes[i] = key, node
    while i > 0:
        parent = (i - 1) // 2
        if keys[parent] <= keys[i]:
            break
        keys[parent], keys[i] = keys[i], keys[parent]
        nodes[parent], nodes[i] = nodes[i], nodes[parent]
        i = parent
    return size + 1


@njit(cache=True)
def _heap_pop(keys, nodes, size):
    key, node = keys[0], nodes[0]
    size -= 1
    keys[0], nodes[0] = keys[size], nodes[size]
    i = 0
    while True:
        a, b, m = 2 * i + 1, 2 * i + 2, i
        if a < size and keys[a] < keys[m]:
            m = a
        if b < size and keys[b] < keys[m]:
            m = b
        if m == i:
            break
        keys[m], keys[i] = keys[i], keys[m]
        nodes[m], nodes[i] = nodes[i], nodes[m]
        i = m
    return key, node, size


@njit(cache=True)
def free_step(inside, cur, d, box):
    """Whether the step to neighbour d cuts no corner (every other cell of its box in A3)."""
    for b in box[d]:
        if b != 0 and not inside[cur + b]:
            return False
    return True


@njit(cache=True)
def _block_of(lin, strides, factor, cstrides):
    """Linear index of the coarse block holding fine cell `lin` (blocks padded by one)."""
    i, rem = lin // strides[0], lin % strides[0]
    j, k = rem // strides[1], rem % strides[1]
    return (i // factor + 1) * cstrides[0] + (j // factor + 1) * cstrides[1] + (k // factor + 1)


@njit(cache=True)
def _astar(
    inside,
    index,
    start,
    goal,
    offsets,
    steps,
    box,
    strides,
    g,
    came,
    seen,
    closed,
    stamp,
    max_expand,
    weight,
    corridor,
    cstamp,
    factor,
    block_i,
    block_j,
    block_k,
    bdist,
    keys,
    nodes,
):
    """26-connected A* with unit (one cell of L-inf travel) steps and the Chebyshev heuristic
    inflated by `weight` >= 1 (weighted A*: the path costs at most `weight` times the least,
    and far fewer cells are expanded on the L-inf metric's plateaus). Ties in f go to the
    node nearest the goal (Euclidean). `steps`: the offsets as (di, dj, dk). With factor > 0
    only cells whose coarse block (block_i[i] + block_j[j] + block_k[k]) holds `cstamp` in
    `corridor` are entered, and the heuristic is also at least factor x (the
    block's distance to the goal's block inside the corridor, less one): still admissible,
    as a step moves one cell and so crosses into at most one block further per axis, and it
    sees the corridor's detours, which the Chebyshev distance does not. `seen`/`closed` hold
    the stamp of the query that wrote them, so the buffers are reused without clearing. Returns the path (linear
    indices, start first) or an empty array."""
    gi, rem = goal // strides[0], goal % strides[0]
    gj, gk = rem // strides[1], rem % strides[1]
    cap = keys.shape[0]
    s0 = index[start]
    seen[s0] = stamp
    g[s0] = 0
    size = _heap_push(keys, nodes, 0, 0.0, start)
    expanded = 0
    while size > 0 and expanded < max_expand:
        _, cur, size = _heap_pop(keys, nodes, size)
        cc = index[cur]
        if closed[cc] == stamp:
            continue
        closed[cc] = stamp
        expanded += 1
        if cur == goal:
            n = int(g[cc])
            out = np.empty(n + 1, dtype=np.int64)
            node = cur
            for k in range(n, -1, -1):
                out[k] = node
                if k:
                    node -= offsets[came[index[node]]]
            return out
        gc = g[cc] + 1
        ci, rem = cur // strides[0], cur % strides[0]
        cj, ck = rem // strides[1], rem % strides[1]
        for d in range(offsets.shape[0]):
            nb = cur + offsets[d]
            cn = index[nb]
            if cn < 0 or closed[cn] == stamp or (seen[cn] == stamp and g[cn] <= gc):
                continue
            i, j, k = ci + steps[d, 0], cj + steps[d, 1], ck + steps[d, 2]
            hb = 0
            if factor > 0:
                blk = block_i[i] + block_j[j] + block_k[k]
                if corridor[blk] != cstamp:
                    continue
                hb = factor * (bdist[blk] - 1)
            if not free_step(inside, cur, d, box):
                continue
            seen[cn] = stamp
            g[cn] = gc
            came[cn] = d
            di, dj, dk = abs(i - gi), abs(j - gj), abs(k - gk)
            h = max(hb, max(di, max(dj, dk)))
            if size >= cap:
                return np.empty(0, dtype=np.int64)
            size = _heap_push(keys, nodes, size, gc + weight * h + 1e-4 * math.sqrt(di * di + dj * dj + dk * dk), nb)
    return np.empty(0, dtype=np.int64)


@njit(cache=True)
def _graph_astar(indptr, indices, node_ijk, start, goal, g, came, seen, closed, stamp, weight, keys, nodes):
    """A* over the block-part graph: unit steps, Chebyshev heuristic on block coordinates.
    Returns the node path (start first) or an empty array."""
    cap = keys.shape[0]
    seen[start] = stamp
    g[start] = 0
    came[start] = -1
    size = _heap_push(keys, nodes, 0, 0.0, start)
    while size > 0:
        _, cur, size = _heap_pop(keys, nodes, size)
        if closed[cur] == stamp:
            continue
        closed[cur] = stamp
        if cur == goal:
            n = int(g[cur])
            out = np.empty(n + 1, dtype=np.int64)
            node = cur
            for k in range(n, -1, -1):
                out[k] = node
                node = came[node]
            return out
        gc = g[cur] + 1
        for e in range(indptr[cur], indptr[cur + 1]):
            nb = indices[e]
            if closed[nb] == stamp or (seen[nb] == stamp and g[nb] <= gc):
                continue
            seen[nb] = stamp
            g[nb] = gc
            came[nb] = cur
            h = max(
                abs(node_ijk[nb, 0] - node_ijk[goal, 0]),
                abs(node_ijk[nb, 1] - node_ijk[goal, 1]),
                abs(node_ijk[nb, 2] - node_ijk[goal, 2]),
            )
            if size >= cap:
                return np.empty(0, dtype=np.int64)
            size = _heap_push(keys, nodes, size, gc + weight * h, nb)
    return np.empty(0, dtype=np.int64)


@njit(cache=True)
def _block_parts(inside, shape, strides, offsets, box, factor, cshape, cstrides, labels, nparts):
    """Label each block's A3 cells by the part (connected inside the block by corner-free
    steps) they belong to: labels[cell] in 0..nparts[block]-1."""
    stack = np.empty(factor**3, dtype=np.int64)
    for bi in range(cshape[0] - 2):
        for bj in range(cshape[1] - 2):
            for bk in range(cshape[2] - 2):
                blk = (bi + 1) * cstrides[0] + (bj + 1) * cstrides[1] + (bk + 1)
                n = 0
                for i in range(bi * factor, min(shape[0], (bi + 1) * factor)):
                    for j in range(bj * factor, min(shape[1], (bj + 1) * factor)):
                        for k in range(bk * factor, min(shape[2], (bk + 1) * factor)):
                            c = i * strides[0] + j * strides[1] + k
                            if not inside[c] or labels[c] >= 0:
                                continue
                            labels[c] = n
                            top = 1
                            stack[0] = c
                            while top > 0:
                                top -= 1
                                cur = stack[top]
                                for d in range(offsets.shape[0]):
                                    nb = cur + offsets[d]
                                    if (
                                        inside[nb]
                                        and labels[nb] < 0
                                        and _block_of(nb, strides, factor, cstrides) == blk
                                        and free_step(inside, cur, d, box)
                                    ):
                                        labels[nb] = n
                                        stack[top] = nb
                                        top += 1
                            n += 1
                nparts[blk] = n


@njit(cache=True)
def _part_edges(
    inside,
    shape,
    strides,
    offsets,
    steps,
    box,
    factor,
    cshape,
    cstrides,
    block_i,
    block_j,
    block_k,
    labels,
    base,
    n_nodes,
):
    """Directed edges (from node, to node) between parts of neighbouring blocks joined by a
    corner-free step (block by block; repeats mostly dropped here, the rest by the caller)."""
    out = np.empty((1 << 16, 2), dtype=np.int64)
    last = np.full(n_nodes, -1, dtype=np.int64)  # last[v] = u: edge u -> v just emitted
    m = 0
    for bi in range(cshape[0] - 2):
        for bj in range(cshape[1] - 2):
            for bk in range(cshape[2] - 2):
                blk = (bi + 1) * cstrides[0] + (bj + 1) * cstrides[1] + (bk + 1)
                for i in range(bi * factor, min(shape[0], (bi + 1) * factor)):
                    for j in range(bj * factor, min(shape[1], (bj + 1) * factor)):
                        for k in range(bk * factor, min(shape[2], (bk + 1) * factor)):
                            c = i * strides[0] + j * strides[1] + k
                            if not inside[c]:
                                continue
                            u = base[blk] + labels[c]
                            for d in range(offsets.shape[0]):
                                nb = c + offsets[d]
                                if not inside[nb]:
                                    continue
                                nblk = block_i[i + steps[d, 0]] + block_j[j + steps[d, 1]] + block_k[k + steps[d, 2]]
                                if nblk == blk:
                                    continue
                                v = base[nblk] + labels[nb]
                                if last[v] == u or not free_step(inside, c, d, box):
                                    continue
                                last[v] = u
                                if m == out.shape[0]:
                                    grown = np.empty((2 * out.shape[0], 2), dtype=np.int64)
                                    grown[:m] = out[:m]
                                    out = grown
                                out[m, 0], out[m, 1] = u, v
                                m += 1
    return out[:m]


@njit(cache=True)
def _corridor(route_blocks, offsets, dilate, corridor, cstamp, bdist, queue):  # dilate: block offsets
    """Stamp the blocks of a coarse route and their 26 neighbours (the corridor), then give
    each its distance in block steps to the goal's block inside the corridor (BFS)."""
    for c in route_blocks:
        corridor[c] = -cstamp  # in the corridor, not yet reached
        for d in range(dilate.shape[0]):
            corridor[c + dilate[d]] = -cstamp
    goal = route_blocks[-1]
    corridor[goal] = cstamp
    bdist[goal] = 0
    queue[0] = goal
    head, tail = 0, 1
    while head < tail:
        cur = queue[head]
        head += 1
        for d in range(offsets.shape[0]):
            nb = cur + offsets[d]
            if corridor[nb] == -cstamp:
                corridor[nb] = cstamp
                bdist[nb] = bdist[cur] + 1
                queue[tail] = nb
                tail += 1


def _cell_numbers(inside: np.ndarray) -> dict[str, np.ndarray]:
    cells = np.flatnonzero(inside)
    index = np.full(inside.size, -1, dtype=np.int32)
    index[cells] = np.arange(len(cells), dtype=np.int32)
    return {"index": index}


class _Buffers:
    """One thread's search state for n nodes, reused by stamp and never cleared. Written
    through once here, so a query finds its pages mapped (first-touch page faults of fresh
    zeroed memory cost more than the search itself)."""

    def __init__(self, n: int) -> None:
        self.g = np.ones(n, dtype=np.int16)
        self.came = np.ones(n, dtype=np.int8)
        self.seen = np.zeros(n, dtype=np.int32)
        self.closed = np.zeros(n, dtype=np.int32)
        for a in (self.seen, self.closed):
            a.fill(0)
        self.stamp = 0

    def next_stamp(self) -> np.int32:
        self.stamp += 1
        return np.int32(self.stamp)


class PartGraph:
    """The blocks' connected parts of A3 and the steps between them, as a CSR graph."""

    def __init__(self, box: PaddedBox, fine_box: np.ndarray, factor: int) -> None:
        """Made once per grid and memory-mapped (planner/derived.py): its search is seconds."""
        blocks = -(-np.array(box.shape, dtype=np.int64) // factor)
        self.factor = factor
        self.cshape = tuple(int(x) + 2 for x in blocks)
        self.cstrides = np.array([self.cshape[1] * self.cshape[2], self.cshape[2], 1], dtype=np.int64)
        # Per axis, fine index -> that axis's share of the block's linear index (no division in loops).
        self.block_axes = tuple((np.arange(m) // factor + 1) * st for m, st in zip(box.shape, self.cstrides))
        g = load_or_make(box.aspect, "part-graph", lambda: self._make(box, fine_box), factor, fine_box)
        self.labels, self.base, self.indptr, self.indices = g["labels"], g["base"], g["indptr"], g["indices"]
        self.node_block, self.node_ijk = g["node_block"], g["node_ijk"]
        self.n_nodes = len(self.node_block)

    def _make(self, box: PaddedBox, fine_box: np.ndarray) -> dict[str, np.ndarray]:
        shape, factor = np.array(box.shape, dtype=np.int64), self.factor
        offsets = (NEIGHBOUR_OFFSETS @ box.strides).astype(np.int64)
        labels = np.full(box.inside.size, -1, dtype=np.int8)
        nparts = np.zeros(int(np.prod(self.cshape)), dtype=np.int64)
        _block_parts(
            box.inside,
            shape,
            box.strides,
            offsets,
            fine_box,
            factor,
            np.array(self.cshape),
            self.cstrides,
            labels,
            nparts,
        )
        base = np.concatenate([[0], np.cumsum(nparts)[:-1]]).astype(np.int64)
        n = int(nparts.sum())
        edges = _part_edges(
            box.inside,
            shape,
            box.strides,
            offsets,
            NEIGHBOUR_OFFSETS.astype(np.int64),
            fine_box,
            factor,
            np.array(self.cshape),
            self.cstrides,
            *self.block_axes,
            labels,
            base,
            n,
        )
        code = np.unique(edges[:, 0] * n + edges[:, 1])  # sorted by from-node, each edge once
        node_block = np.repeat(np.arange(len(nparts), dtype=np.int64), nparts)
        return {
            "labels": labels,
            "base": base,
            "indptr": np.searchsorted(code // n, np.arange(n + 1)).astype(np.int64),
            "indices": code % n,
            "node_block": node_block,
            "node_ijk": np.stack(np.unravel_index(node_block, self.cshape), axis=1).astype(np.int64),
        }

    def node_of(self, lin: int, strides: np.ndarray) -> int:
        return int(self.base[_block_of(lin, strides, self.factor, self.cstrides)] + self.labels[lin])


class GridSearch:
    """Corridor A* over the time field's padded box; per-thread buffers."""

    MAX_EXPAND = 3_000_000
    WEIGHT = 1.05  # paths within 5 % of the grid's least time (the PTP target is 10 %)
    COARSE_WEIGHT = 1.3  # the route only places the corridor; the fine search inside it sets the time
    # The corridor: the route's blocks and their neighbours sharing a face or an edge (L1
    # offset <= 2, 18 of them): between all 26 neighbours (slower, slightly better paths) and
    # faces only (faster, noticeably worse paths); the CHANGELOG has the comparison.
    DILATE_L1 = 2

    def __init__(self, box: PaddedBox, fine_box: np.ndarray, factor: int = FACTOR) -> None:
        """`box`: the time field (its A3 mask, strides); `fine_box`: its per-step corner
        offsets (the planning field's no-corner-cutting rule)."""
        self.fine = box
        self.fine_offsets = (NEIGHBOUR_OFFSETS @ box.strides).astype(np.int64)
        self.fine_box = fine_box
        self.factor = factor
        self.graph = PartGraph(box, fine_box, factor)
        self.cstrides = self.graph.cstrides
        self.coarse_offsets = (NEIGHBOUR_OFFSETS @ self.cstrides).astype(np.int64)
        self.steps = NEIGHBOUR_OFFSETS.astype(np.int64)
        self.dilate = self.coarse_offsets[np.abs(NEIGHBOUR_OFFSETS).sum(axis=1) <= self.DILATE_L1]
        self.block_axes = self.graph.block_axes
        self.index = load_or_make(box.aspect, "cell-numbers", lambda: _cell_numbers(box.inside))[
            "index"
        ]  # box cell -> A3 cell
        self.n_cells = len(box.aspect.cells)
        self._local = threading.local()
        self.fallbacks = 0  # searches the corridor could not answer (run on the whole grid)

    def _state(self):
        st = getattr(self._local, "state", None)
        if st is None or max(st[0].stamp, st[1].stamp) >= np.iinfo(np.int32).max - 2:
            nodes = self.graph.n_nodes
            blocks = int(np.prod(self.graph.cshape))
            st = (
                _Buffers(self.n_cells),
                _Buffers(nodes),
                np.zeros(nodes, dtype=np.int64),
                np.zeros(blocks, dtype=np.int32),
                np.zeros(blocks, dtype=np.int32),
                np.empty(blocks, dtype=np.int64),
                np.full(HEAP_CAP, 0.0),
                np.full(HEAP_CAP, 0, dtype=np.int64),
            )
            self._local.state = st
        return st

    def cell_path(self, q0: np.ndarray, qf: np.ndarray) -> np.ndarray | None:
        """Centres of a least-time (to WEIGHT) grid path between the cells of q0 and qf."""
        f, gr = self.fine, self.graph
        a, b = f.lin(q0), f.lin(qf)
        if a is None or b is None or not f.inside[a] or not f.inside[b]:
            return None
        fine, coarse, came, corridor, bdist, queue, keys, nodes = self._state()
        cstamp = coarse.next_stamp()
        route = _graph_astar(
            gr.indptr,
            gr.indices,
            gr.node_ijk,
            gr.node_of(a, f.strides),
            gr.node_of(b, f.strides),
            coarse.g,
            came,
            coarse.seen,
            coarse.closed,
            cstamp,
            self.COARSE_WEIGHT,
            keys,
            nodes,
        )
        if not len(route):
            return None  # not connected inside A3 (the fine search could not do better)
        _corridor(gr.node_block[route], self.coarse_offsets, self.dilate, corridor, cstamp, bdist, queue)
        path = self._fine(a, b, fine, corridor, cstamp, bdist, self.factor, keys, nodes)
        if not len(path):  # not expected (see the module doc); the whole grid then
            self.fallbacks += 1
            path = self._fine(a, b, fine, corridor, cstamp, bdist, 0, keys, nodes)
        return f.centres(path) if len(path) else None

    def _fine(self, a, b, buf: _Buffers, corridor, cstamp, bdist, factor, keys, nodes) -> np.ndarray:
        f = self.fine
        return _astar(
            f.inside,
            self.index,
            a,
            b,
            self.fine_offsets,
            self.steps,
            self.fine_box,
            f.strides,
            buf.g,
            buf.came,
            buf.seen,
            buf.closed,
            buf.next_stamp(),
            self.MAX_EXPAND,
            self.WEIGHT,
            corridor,
            cstamp,
            factor,
            *self.block_axes,
            bdist,
            keys,
            nodes,
        )
