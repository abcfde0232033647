"""The aspect A3 as a joint-space voxel grid (paper eq. 3; docs/planning.md).

Built once per geometry by a breadth-first flood fill from Q_C over face-neighbouring
valid cells, so the result is the path-connected component of Q_C by construction. Each
wavefront is evaluated as one batch by the compiled exact check (planner/kernels); the
platform rotation of a new cell is found by Newton continuation from its parent, which
keeps the assembly branch the device is in. Each cell then gets a certificate valid over
the whole cell (planner/bounds.py), which lets the certifier pass the interior of A3 without
forward kinematics. The grid is cached on disk under a key made of the geometry file's
hash and the resolution, and rebuilt when either changes.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from planner.bounds import (
    SIGMA_RATIO,
    SIGMA_SAFETY,
    clearance_rate,
    half_diagonal,
    moving_r_max,
    pair_rate_coefficients,
)
from planner.geometry import Geometry
from planner.rotations import matrix_to_quat, quat_to_matrix
from planner.validity import ValidityChecker, reason_names

CACHE_FORMAT = 3  # 2: cell certificates; 3: their clearance bound per pair
NEIGHBOUR_OFFSETS = np.array(
    sorted(
        ([i, j, k] for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) != (0, 0, 0)),
        key=lambda o: sum(map(abs, o)),
    )
)

ProgressFn = Callable[[int, int, int], None]  # (wavefront, cells evaluated, cells valid)


def cache_dir() -> Path:
    """Where aspect grids are kept: $QSPM_CACHE_DIR, else $XDG_CACHE_HOME/qspm, else ~/.cache/qspm."""
    env = os.environ.get("QSPM_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "qspm"


def cache_path(geometry: Geometry, resolution: float | None = None) -> Path:
    res_deg = np.degrees(resolution if resolution is not None else geometry.aspect_resolution)
    return cache_dir() / f"aspect-{geometry.sha256[:16]}-{res_deg:g}deg.npz"


@dataclass
class Aspect:
    """A3 on a grid: cell (i, j, k) has centre lower + index * resolution (radians)."""

    geometry_sha256: str
    lower: np.ndarray  # (3,) rad, centre of cell 0
    resolution: float  # rad
    shape: tuple[int, int, int]
    cells: np.ndarray  # sorted linear indices of valid cells (int64)
    quats: np.ndarray  # (n, 4) float32 platform rotation of each valid cell (FK seeds)
    build_seconds: float
    evaluated: int
    # Per cell (aligned with `cells`): lower bounds over the whole cell, and whether they
    # certify it (planner/bounds.py).
    clear_lb: np.ndarray  # float32, mm
    eta_lb: np.ndarray  # float32
    certified: np.ndarray  # bool

    # Dense grids, made on first use: a one-shot `qspm check` needs neither.
    @cached_property
    def mask(self) -> np.ndarray:
        """bool, shape: which cells are in A3."""
        return _mask(self.cells, self.shape)

    @cached_property
    def certified_flat(self) -> np.ndarray:
        """bool, prod(shape): which cells are certified (what the voxel traversal reads)."""
        return _mask(self.cells[self.certified], self.shape).reshape(-1)

    @cached_property
    def deep(self) -> Aspect:
        """The certified cells whose 26 neighbours are certified too, as a grid of their own:
        any state within one cell of a point of one of them lies in certified cells, so a
        path through them has room for an execution tube up to a cell wide (planner/tube.py;
        the planners search here for paths that keep a tube's width from dA3)."""
        from dataclasses import replace

        idx = np.stack(np.unravel_index(self.cells, self.shape), axis=1)
        certified = self.certified_flat
        keep = self.certified.copy()
        dims = np.array(self.shape)
        for d in NEIGHBOUR_OFFSETS:
            nb = idx + d
            inside = np.all((nb >= 0) & (nb < dims), axis=1)
            lin = np.zeros(len(idx), dtype=np.int64)
            lin[inside] = np.ravel_multi_index(nb[inside].T, self.shape)
            keep &= inside & certified[lin]
        return replace(
            self,
            cells=self.cells[keep],
            quats=self.quats[keep],
            clear_lb=self.clear_lb[keep],
            eta_lb=self.eta_lb[keep],
            certified=self.certified[keep],
        )

    # ----- indexing ------------------------------------------------------------------
    @property
    def volume_deg3(self) -> float:
        return float(len(self.cells)) * float(np.degrees(self.resolution)) ** 3

    def index_of(self, q: np.ndarray) -> np.ndarray:
        """Nearest cell index (N, 3) for joint values (N, 3); may fall outside the grid."""
        return np.rint((np.atleast_2d(q) - self.lower) / self.resolution).astype(np.int64)

    def centre(self, idx: np.ndarray) -> np.ndarray:
        return self.lower + np.asarray(idx) * self.resolution

    def contains(self, q: np.ndarray) -> np.ndarray:
        """Whether the cell nearest each Q is in A3 (grid lookup, the fast check)."""
        idx = self.index_of(q)
        inside = np.all((idx >= 0) & (idx < np.array(self.shape)), axis=-1)
        out = np.zeros(len(idx), dtype=bool)
        if np.any(inside):
            i = idx[inside]
            out[inside] = self.mask[i[:, 0], i[:, 1], i[:, 2]]
        return out

    def _lookup(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        inside = np.all((idx >= 0) & (idx < np.array(self.shape)), axis=-1)
        lin = np.where(inside, np.ravel_multi_index(np.clip(idx, 0, np.array(self.shape) - 1).T, self.shape), -1)
        pos = np.clip(np.searchsorted(self.cells, lin), 0, len(self.cells) - 1)
        return inside & (self.cells[pos] == lin), pos

    def seeds(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Platform-rotation seeds for Q from the nearest A3 cell, or from an A3 cell among
        its 26 neighbours (states just outside the grid near dA3): (R (N, 3, 3), found).
        A seed only picks the assembly branch; the exact checker decides validity.
        (kernels.grid_seeds is the compiled twin the certifier uses.)"""
        idx = self.index_of(q)
        found, pos = self._lookup(idx)
        if not found.all():
            for off in NEIGHBOUR_OFFSETS:
                miss = np.flatnonzero(~found)
                if not len(miss):
                    break
                f2, p2 = self._lookup(idx[miss] + off)
                found[miss[f2]] = True
                pos[miss[f2]] = p2[f2]
        r = np.broadcast_to(np.eye(3), (len(idx), 3, 3)).copy()
        if np.any(found):
            r[found] = quat_to_matrix(self.quats[pos[found]].astype(float))
        return r, found

    def touches(self, q: np.ndarray) -> np.ndarray:
        """Whether each Q's cell or one of its 26 neighbours is an A3 cell. A valid state
        there is connected to Q_C's component at the grid's resolution: that is what "in A3"
        means for a state (a state on a certified path may sit in a cell the 1-degree grid
        left out, next to one it kept)."""
        return self.seeds(np.atleast_2d(q))[1]

    def entry(self, q: np.ndarray) -> np.ndarray | None:
        """For a state whose own cell is not in A3: the centre of the nearest A3 cell among
        its 26 neighbours (where grid planners can start), or None."""
        idx = self.index_of(np.asarray(q)[None])[0]
        cand = idx + NEIGHBOUR_OFFSETS
        found, _ = self._lookup(cand)
        if not found.any():
            return None
        centres = self.centre(cand[found])
        return centres[int(np.argmin(np.linalg.norm(centres - q, axis=1)))]

    def segment_inside(self, q0: np.ndarray, q1: np.ndarray, step: float | None = None) -> bool:
        """Grid check of the straight joint segment q0 -> q1 (samples every half cell)."""
        step = step or self.resolution / 2
        n = max(2, int(np.ceil(np.max(np.abs(q1 - q0)) / step)) + 1)
        t = np.linspace(0.0, 1.0, n)[:, None]
        return bool(np.all(self.contains(q0 + t * (q1 - q0))))

    # ----- boundary ------------------------------------------------------------------
    def boundary_cells(self) -> np.ndarray:
        """Linear indices of valid cells with at least one face neighbour outside A3."""
        return shell(self.mask)

    def certified_boundary_cells(self) -> np.ndarray:
        """Linear indices of certified cells with at least one face neighbour not certified."""
        return shell(self.certified_flat.reshape(self.shape))

    def sample_boundary(self, n: int, rng: np.random.Generator, checker: ValidityChecker | None = None) -> np.ndarray:
        """n points just inside dA3: centres of boundary cells, exactly re-checked when a checker
        is given (a cell whose centre fails the exact check is skipped)."""
        cells = self.boundary_cells()
        out: list[np.ndarray] = []
        order = rng.permutation(len(cells))
        for lin in cells[order]:
            q = self.centre(np.array(np.unravel_index(lin, self.shape)))
            if checker is not None:
                seed, _ = self.seeds(q[None])
                if not checker.check(q, seed=seed[0]).valid:
                    continue
            out.append(q)
            if len(out) == n:
                break
        return np.array(out).reshape(-1, 3)

    # ----- persistence ---------------------------------------------------------------
    def save(self, path: Path) -> None:
        save_npz_atomic(
            path,
            False,
            format=CACHE_FORMAT,
            geometry_sha256=self.geometry_sha256,
            lower=self.lower,
            resolution=self.resolution,
            shape=np.array(self.shape),
            cells=self.cells,
            quats=self.quats,
            build_seconds=self.build_seconds,
            evaluated=self.evaluated,
            clear_lb=self.clear_lb,
            eta_lb=self.eta_lb,
            certified=self.certified,
        )

    @classmethod
    def load(cls, path: Path) -> Aspect:
        with np.load(path) as z:
            if int(z["format"]) != CACHE_FORMAT:
                raise ValueError(f"aspect cache {path} has format {int(z['format'])}, expected {CACHE_FORMAT}")
            shape = tuple(int(s) for s in z["shape"])
            cells = z["cells"]
            return cls(
                geometry_sha256=str(z["geometry_sha256"]),
                lower=z["lower"],
                resolution=float(z["resolution"]),
                shape=shape,  # type: ignore[arg-type]
                cells=cells,
                quats=z["quats"],
                build_seconds=float(z["build_seconds"]),
                evaluated=int(z["evaluated"]),
                clear_lb=z["clear_lb"],
                eta_lb=z["eta_lb"],
                certified=z["certified"],
            )


def save_npz_atomic(path: Path, compressed: bool, **arrays) -> None:
    """A cache file written whole or not at all: to a temporary file of this writer's own
    (process and thread), then renamed. A concurrent reader never sees half a file, and two
    processes building the same cache at once (the test suite and a CLI it starts, say) no
    longer share one temporary name: the second rename found the file already moved."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.stem}.{os.getpid()}-{threading.get_ident()}.tmp.npz")
    try:
        (np.savez_compressed if compressed else np.savez)(tmp, **arrays)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _mask(cells: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    mask = np.zeros(int(np.prod(shape)), dtype=bool)
    mask[cells] = True
    return mask.reshape(shape)


def shell(m: np.ndarray) -> np.ndarray:
    """Linear indices of the cells of a boolean grid with a face neighbour outside it (or
    the grid's edge)."""
    interior = m.copy()
    for axis in range(3):
        for shift in (1, -1):
            nb = np.roll(m, shift, axis=axis)
            edge = [slice(None)] * 3
            edge[axis] = 0 if shift == 1 else -1
            nb[tuple(edge)] = False
            interior &= nb
    return np.flatnonzero(m & ~interior)


def build_aspect(
    checker: ValidityChecker, resolution: float | None = None, progress: ProgressFn | None = None
) -> Aspect:
    """Flood-fill A3 from the isotropic home over valid face-neighbouring cells, one
    wavefront at a time (kernels.next_wave), its cells checked by the compiled exact check
    on every core; then certify each cell over its whole extent (kernels.cell_bounds)."""
    from planner import kernels  # numba, imported only by what builds or screens

    g = checker.geometry
    fields = kernels.geometry_fields(*kernels.pack_geometry(checker))
    res = resolution if resolution is not None else g.aspect_resolution
    t0 = time.perf_counter()
    home = g.q_home
    span = g.joint_upper - g.joint_lower
    shape = tuple(int(s) for s in np.rint(span / res).astype(int))
    # Align the grid so that the home reading is a cell centre.
    home_idx = np.rint((home - g.joint_lower) / res).astype(np.int64)
    lower = home - home_idx * res
    r_home, _ = checker.assemble(home)
    if r_home is None:
        raise ValueError("the home configuration does not assemble")
    r_max = moving_r_max(checker.collision)
    pair_coef = np.array(pair_rate_coefficients(checker.collision), dtype=float).reshape(-1, 2)
    # Exact clearances up to what a cell with sigma_max(J) <= 2 needs; above, lower bounds.
    cutoff = g.margin_mm + clearance_rate(r_max, 2.0) * half_diagonal(res)
    evaluate = kernels.Kernels(checker).evaluate
    r, reasons, eta, sigma, _, pair_clear = evaluate(home[None], r_home[None], cutoff, 6)
    if reasons[0]:
        raise ValueError(f"the home configuration is not valid: {reason_names(int(reasons[0]))}")
    home_lin = int(np.ravel_multi_index(home_idx, shape))
    seen = np.zeros(int(np.prod(shape)), dtype=np.bool_)
    seen[home_lin] = True
    frontier, frontier_r = np.array([home_lin]), r
    kept = [(frontier, r, eta, sigma, pair_clear.astype(np.float32))]
    evaluated, valid_count, wave = 1, 1, 0
    dims, lower_c = np.array(shape, dtype=np.int64), np.ascontiguousarray(lower)
    workers = max(1, min(8, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1))

    def check(chunk: tuple[np.ndarray, np.ndarray]):
        return evaluate(chunk[0], chunk[1], cutoff, 6)  # compiled without the GIL: threads run in parallel

    with ThreadPoolExecutor(workers, thread_name_prefix="aspect") as pool:
        while len(frontier):
            wave += 1
            lin, parent, q = kernels.next_wave(frontier, seen, dims, lower_c, float(res))
            if not len(lin):
                break
            seeds = frontier_r[parent]
            parts = list(pool.map(check, zip(np.array_split(q, workers), np.array_split(seeds, workers), strict=True)))
            r, reasons, eta, sigma, _, pair_clear = (np.concatenate([p[i] for p in parts]) for i in range(6))
            ok = reasons == 0
            evaluated += len(lin)
            valid_count += int(ok.sum())
            frontier, frontier_r = lin[ok], r[ok]
            kept.append((frontier, frontier_r, eta[ok], sigma[ok], pair_clear[ok].astype(np.float32)))
            if progress is not None:
                progress(wave, evaluated, valid_count)
    cells, rots, eta, sigma, pair_clear = (np.concatenate(x) for x in zip(*kept, strict=True))
    order = np.argsort(cells)
    cells, rots, eta, sigma, pair_clear = cells[order], rots[order], eta[order], sigma[order], pair_clear[order]
    pos_map = np.full(int(np.prod(shape)), -1, dtype=np.int32)
    pos_map[cells] = np.arange(len(cells), dtype=np.int32)
    coords = np.stack(np.unravel_index(cells, shape), axis=1).astype(np.int64)
    pose = kernels.relative_poses(rots, fields["ee_off"], fields["ws"])
    clear_lb, eta_lb, _, certified = kernels.cell_bounds(
        coords,
        np.array(shape, dtype=np.int64),
        pos_map,
        eta,
        sigma,
        pair_clear,
        pose,
        fields["ws"],
        float(res),
        pair_coef,
        SIGMA_SAFETY,
        SIGMA_RATIO,
        float(g.margin_mm),
        float(g.eta_threshold),
    )
    return Aspect(
        geometry_sha256=g.sha256,
        lower=lower,
        resolution=res,
        shape=shape,  # type: ignore[arg-type]
        cells=cells.astype(np.int64),
        quats=matrix_to_quat(rots).astype(np.float32),
        build_seconds=time.perf_counter() - t0,
        evaluated=evaluated,
        clear_lb=clear_lb,
        eta_lb=eta_lb,
        certified=certified,
    )


def load_cached(geometry: Geometry, resolution: float | None = None) -> Aspect | None:
    """The cached aspect for this geometry, or None when it is missing, corrupt, of an old
    format or another geometry's (never built here)."""
    path = cache_path(geometry, resolution)
    try:
        aspect = Aspect.load(path)
    except (OSError, ValueError, KeyError):
        return None
    return aspect if aspect.geometry_sha256 == geometry.sha256 else None


def load_or_build(
    checker: ValidityChecker,
    resolution: float | None = None,
    rebuild: bool = False,
    progress: ProgressFn | None = None,
) -> tuple[Aspect, bool]:
    """The cached aspect for this geometry, built (and cached) when missing or stale.
    Returns (aspect, built_now)."""
    path = cache_path(checker.geometry, resolution)
    if not rebuild and (aspect := load_cached(checker.geometry, resolution)) is not None:
        return aspect, False
    aspect = build_aspect(checker, resolution, progress)
    aspect.save(path)
    return aspect, True


def nonconvexity_share(aspect: Aspect, points: np.ndarray, target: np.ndarray) -> float:
    """Share of straight joint segments point -> target that leave A3 (grid check)."""
    if not len(points):
        return 0.0
    leave = [not aspect.segment_inside(p, target) for p in points]
    return float(np.mean(leave))
