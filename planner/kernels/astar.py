"""Compiled A* on the A3 grid for planner/planners/gridsearch.py: a bounded binary heap, the
fine search in a corridor, the search on the blocks' part graph, and the graph's making."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

HEAP_CAP = 1 << 20  # open-list entries per search (a corridor search pushes tens of thousands)


@njit(cache=True, nogil=True)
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


@njit(cache=True, nogil=True)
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


@njit(cache=True, nogil=True)
def free_step(inside, cur, d, box):
    """Whether the step to neighbour d cuts no corner (every other cell of its box in A3)."""
    for b in box[d]:
        if b != 0 and not inside[cur + b]:
            return False
    return True


@njit(cache=True, nogil=True)
def _block_of(lin, strides, factor, cstrides):
    """Linear index of the coarse block holding fine cell `lin` (blocks padded by one)."""
    i, rem = lin // strides[0], lin % strides[0]
    j, k = rem // strides[1], rem % strides[1]
    return (i // factor + 1) * cstrides[0] + (j // factor + 1) * cstrides[1] + (k // factor + 1)


@njit(cache=True, nogil=True)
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


@njit(cache=True, nogil=True)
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


@njit(cache=True, nogil=True)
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


@njit(cache=True, nogil=True)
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


@njit(cache=True, nogil=True)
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
