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

import threading

import numpy as np

from planner.aspect import NEIGHBOUR_OFFSETS
from planner.derived import load_or_make
from planner.kernels.astar import (
    HEAP_CAP,
    _astar,
    _block_of,
    _block_parts,
    _corridor,
    _graph_astar,
    _part_edges,
)
from planner.planners.fields import PaddedBox

FACTOR = 4  # fine cells per coarse block edge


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
