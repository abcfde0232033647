"""Certified cells (planner/bounds.py) against the exact checker: every state of a certified
cell is valid, the voxel traversal finds every uncertified cell a segment passes, and a path
certified by cells alone is one the exact certifier accepts too."""

from __future__ import annotations

import math

import numpy as np
import pytest

from planner.certify import Certifier
from planner.kernels import Kernels, uncovered

SEGMENTS = 10_000
DENSE_STEP = math.radians(0.02)


def _random_segments(aspect, rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 2, 3) segments starting anywhere in A3's cells (half of them in cells next to an
    uncertified one, where the bounds are tight), 0.2 to 4 degrees long, any direction."""
    cert = aspect.cells[aspect.certified]
    edge = np.zeros(len(aspect.cells), dtype=bool)
    flat = aspect.certified_flat
    coords = np.stack(np.unravel_index(aspect.cells, aspect.shape), axis=1)
    for off in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)):
        nb = np.clip(coords + off, 0, np.array(aspect.shape) - 1)
        edge |= aspect.certified & ~flat[np.ravel_multi_index(nb.T, aspect.shape)]
    near = aspect.cells[edge]
    start_cells = np.concatenate([rng.choice(cert, n // 2), rng.choice(near, n - n // 2)])
    idx = np.stack(np.unravel_index(start_cells, aspect.shape), axis=1)
    start = aspect.centre(idx) + rng.uniform(-0.5, 0.5, (n, 3)) * aspect.resolution
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    length = np.radians(rng.uniform(0.2, 4.0, n))[:, None]
    return np.stack([start, start + direction * length], axis=1)


def test_every_state_of_a_certified_cell_passes_a_dense_exact_recheck(checker, aspect):
    """10 000 random segments sampled every 0.02 degrees: each sample whose cell is certified
    is valid by the exact check (compiled checker; the closest ones by FCL too), and each
    sample whose cell is not certified lies in a part the traversal hands to the exact
    certifier."""
    rng = np.random.default_rng(20261215)
    segs = _random_segments(aspect, rng, SEGMENTS)
    certifier = Certifier(checker, aspect)
    kern = Kernels(checker)
    margin = checker.geometry.margin_mm
    checked = missed = 0
    closest: list[tuple[float, np.ndarray, np.ndarray]] = []
    for batch in np.array_split(np.arange(SEGMENTS), 20):
        qs, in_cert, in_part = [], [], []
        for s in batch:
            a, b = segs[s]
            n = max(2, int(np.ceil(np.linalg.norm(b - a) / DENSE_STEP)) + 1)
            t = np.linspace(0.0, 1.0, n)
            q = a + t[:, None] * (b - a)
            lin_ok = _certified_at(aspect, q)
            parts, *_ = uncovered(np.ascontiguousarray(segs[s]), *certifier._cell_args, certifier.merge_gap)
            part = np.zeros(n, dtype=bool)
            for row in parts:
                part |= (t >= row[1] - 1e-12) & (t <= row[3] + 1e-12)
            qs.append(q)
            in_cert.append(lin_ok)
            in_part.append(part)
        q = np.concatenate(qs)
        ok_cells = np.concatenate(in_cert)
        part = np.concatenate(in_part)
        missed += int(np.sum(~ok_cells & ~part))
        todo = q[ok_cells]
        seeds, found = certifier.seeds(todo)
        assert found.all()
        r, reasons, _, _, clear, _ = kern.evaluate(todo, seeds, margin, 8)
        bad = np.flatnonzero(reasons != 0)
        assert not len(bad), (
            f"{len(bad)} states of certified cells fail the exact check, e.g. {np.degrees(todo[bad[0]])}"
        )
        checked += len(todo)
        k = int(np.argmin(clear))
        closest.append((float(clear[k]), todo[k], r[k]))
    assert missed == 0, f"{missed} samples in uncertified cells outside every exact part"
    assert checked > 500_000  # states of certified cells checked (about 880 000)
    # FCL itself at the closest samples found.
    for _, q, r in sorted(closest, key=lambda c: c[0])[:5]:
        assert checker.check(q, seed=r).valid


def _certified_at(aspect, q: np.ndarray) -> np.ndarray:
    idx = aspect.index_of(q)
    inside = np.all((idx >= 0) & (idx < np.array(aspect.shape)), axis=1)
    lin = np.ravel_multi_index(np.clip(idx, 0, np.array(aspect.shape) - 1).T, aspect.shape)
    return inside & aspect.certified_flat[lin]


def test_a_path_certified_by_cells_alone_is_certified_exactly_too(checker, aspect):
    certifier = Certifier(checker, aspect)
    rng = np.random.default_rng(7)
    segs = _random_segments(aspect, rng, 400)
    both = 0
    for seg in segs:
        fast = certifier.certify(seg)
        if fast.ok and fast.exact_parts == 0:
            assert fast.samples == 0 and fast.by_cells == pytest.approx(1.0) and fast.cells >= 1
            assert fast.min_clearance_mm >= checker.geometry.margin_mm and fast.fcl_min_clearance_mm is None
            assert certifier.certify_exact(seg).ok
            both += 1
    assert both > 100


def test_cell_bounds_are_below_the_centre_values(checker, aspect):
    """A cell's bounds never exceed what was measured at its centre, and a certified cell's
    bounds clear the geometry's thresholds."""
    cert = aspect.certified
    assert 0.3 < cert.mean() < 0.9  # most of the interior; none of the boundary layer
    g = checker.geometry
    assert np.all(aspect.clear_lb[cert] >= g.margin_mm) and np.all(aspect.eta_lb[cert] >= g.eta_threshold)
    q = aspect.centre(np.stack(np.unravel_index(aspect.cells[cert][:2000], aspect.shape), 1))
    seeds, _ = Certifier(checker, aspect).seeds(q)
    _, reasons, eta, _, clear, _ = Kernels(checker).evaluate(q, seeds, 1e9, 8)
    assert np.all(reasons == 0)
    assert np.all(aspect.eta_lb[cert][:2000] <= eta + 1e-6) and np.all(aspect.clear_lb[cert][:2000] <= clear + 1e-6)


def _arc_position(wp: np.ndarray, seg: int, t: float) -> float:
    lengths = np.linalg.norm(np.diff(wp, axis=0), axis=1)
    return float(lengths[:seg].sum() + t * lengths[seg])


def test_parts_closer_than_the_merge_gap_are_one(checker, aspect):
    """kernels.uncovered with a merge gap: every part it finds without one lies inside one of
    its parts, the parts it keeps apart are at least the gap apart along the path, and the
    runs it merges no longer count as covered by cells."""
    certifier = Certifier(checker, aspect)
    rng = np.random.default_rng(11)
    gap = certifier.merge_gap
    merged_any = 0
    all_segs = _random_segments(aspect, rng, 1200)
    for k in range(300):
        # Polylines of five waypoints through A3's cells near its boundary: many short parts.
        segs = all_segs[4 * k : 4 * k + 4]
        wp = np.ascontiguousarray(np.concatenate([segs[0], segs[1:, 1]]))
        fine, _, _, _, covered_fine, length = uncovered(wp, *certifier._cell_args, 0.0)
        coarse, _, _, _, covered, length2 = uncovered(wp, *certifier._cell_args, gap)
        assert length2 == length and covered <= covered_fine + 1e-12
        spans = [(_arc_position(wp, int(r[0]), r[1]), _arc_position(wp, int(r[2]), r[3])) for r in coarse]
        for r in fine:
            a, b = _arc_position(wp, int(r[0]), r[1]), _arc_position(wp, int(r[2]), r[3])
            assert any(lo - 1e-12 <= a and b <= hi + 1e-12 for lo, hi in spans)
        for (_, end), (start, _) in zip(spans, spans[1:]):
            assert start - end >= gap - 1e-12
        merged_any += len(coarse) < len(fine)
    assert merged_any > 20
