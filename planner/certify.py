"""Certification: every returned path is re-checked with the exact checker, except where it
runs through certified cells of the aspect grid.

Fast path: an exact voxel traversal of the polyline (kernels.uncovered) finds the parts that
run only through certified cells (each a closed grid cell every state of which is valid with
the full margin, planner/bounds.py): those need no forward kinematics at all. The other
parts (near dA3) go to the adaptive exact certifier below. The certificate says how much of
the length each way certified, and how many cells and exact parts it took.

The exact certifier's bound (why its samples are enough): every point of every moving solid
moves at most r_max*K*|dq|_2, so two solids approach at most rate = 2*r_max*K mm per rad
(planner/bounds.py). Per checked pair the certifier uses that pair's own rate, the sum of
its two solids' reaches (a proximal link's r_max times |d_i|, the share of the step its own
joint i takes, since it turns about a fixed axis by that joint's step alone; a platform
solid's r_max times M; a distal arc's 2 r_max times M; M = max(1, w)), never more
than the one-for-all rate. w bounds the platform's turn rate along the interval's own
direction d: max |J d| at its two ends plus 0.25 s_J, at most 1.25 s_J (s_J is the larger
sigma_max(J) of an interval's two ends; intervals start at 2 deg and are split wherever
sigma_max differs by more than 10 % between the ends, so J changes little inside one; the
0.25 s_J covers that; bounds.turn_rate). Between samples k and k+1, a distance h apart, with
exact clearances c_k and c_k+1 of a pair, that pair's clearance over the continuous motion
is at least (c_k + c_k+1 - rate*h) / 2. Intervals are bisected until rate*h <= c_k + c_k+1 -
margin for every pair, so the whole motion keeps at least margin/2 of clearance while every
sample keeps the full margin. eta and W_app are checked at every sample; where
eta is below 1.5*eta_thr the samples are at most 0.1 deg apart. The platform rotation of
each new sample is found by Newton from its neighbour and the rotation step must stay within
what J allows, so the assembly branch cannot jump.
Samples are checked by the compiled kernel (kernels.certify_parts: the same computation as
the numpy checker and the same solids as FCL, all held equal by the tests); at the closest
sample, every pair within FCL_WINDOW_MM of the margin is re-checked with FCL itself.
"""

from __future__ import annotations

import math
from functools import cached_property
from typing import NamedTuple

import numpy as np

from planner.aspect import NEIGHBOUR_OFFSETS, Aspect
from planner.bounds import SIGMA_SAFETY, pair_joint_rate_coefficients
from planner.derived import load_or_make
from planner.kernels import CF_FIXED, CI_FIXED, Kernels, certify_request, check_ends, grid_seeds, row_starts
from planner.polyline import nearest_segment
from planner.screen import GridScreen
from planner.validity import COLLISION, ValidityChecker, reason_names

MAX_STEP = math.radians(2.0)
ETA_FINE_STEP = math.radians(0.1)
ETA_NEAR_FACTOR = 1.5
MIN_STEP = 1e-5  # rad: an interval that still needs splitting below this is not certifiable
# Clearances above this are lower bounds (conservative). At the 2 deg maximum step the bound
# needs c_k + c_k+1 >= rate*h + margin, about 32 mm for sigma_max(J) ~ 1, so a bound of 20 mm
# per sample rarely forces more than one split; below it distances are exact.
CLEARANCE_CUTOFF_MM = 20.0
FCL_WINDOW_MM = 5.0  # pairs within margin + this at the closest sample go to FCL (none: no FCL call)
MAX_SAMPLES = 200_000
NEWTON_ITERS = 8  # per sample, from its neighbour's rotation (or its grid seed)
# Exact parts closer than this along the path are certified as one (kernels.uncovered): two
# parts 1 deg apart cost two sets of end samples, one part an interval across the gap.
MERGE_GAP = MAX_STEP


def _read_only(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)  # as the mapped cache arrays are: numba compiles one signature for both
    return a


_NO_QUOTIENTS = (_read_only(np.zeros((2, 1))), _read_only(np.zeros(2)))  # the line alone reads none


def _radius_near(wp: np.ndarray, rad: np.ndarray, q: np.ndarray) -> float:
    """The tube radius the certifier gave a sample at q: its segment's larger end radius."""
    k, _ = nearest_segment(q, wp)
    return float(max(rad[k], rad[k + 1]))


def tube_quotients(checker: ValidityChecker, aspect: Aspect) -> dict[str, np.ndarray]:
    """Certifier.tube_quotients, made: the exact check at every A3 cell's centre (compiled,
    from the cell's stored rotation), then per cell the largest |difference| / distance of
    eta and of each W_app pose angle to its 26 neighbours that are A3 cells."""
    from planner.kernels import geometry_fields, pack_geometry, relative_poses
    from planner.rotations import quat_to_matrix

    idx = np.stack(np.unravel_index(aspect.cells, aspect.shape), axis=1)
    q = aspect.lower + idx * aspect.resolution
    kernels = Kernels(checker)
    r, _, eta, _, _, _ = kernels.evaluate(q, quat_to_matrix(aspect.quats.astype(float)), checker.geometry.margin_mm, 6)
    fields = geometry_fields(*pack_geometry(checker))
    pose = relative_poses(r, fields["ee_off"], fields["ws"])
    pos = np.full(int(np.prod(aspect.shape)), -1, dtype=np.int64)
    pos[aspect.cells] = np.arange(len(aspect.cells))
    dims = np.array(aspect.shape)
    strides = np.array([dims[1] * dims[2], dims[2], 1])
    out = np.zeros((2, len(aspect.cells)))
    for d in NEIGHBOUR_OFFSETS:
        inside = np.all((idx + d >= 0) & (idx + d < dims), axis=1)
        src = np.flatnonzero(inside)
        there = pos[aspect.cells[src] + int(d @ strides)]
        src, dst = src[there >= 0], there[there >= 0]
        dist = aspect.resolution * float(np.linalg.norm(d))
        d_eta = np.abs(eta[src] - eta[dst]) / dist
        turn = np.abs(np.remainder(pose[src] - pose[dst] + math.pi, 2 * math.pi) - math.pi)  # wrapped angle steps
        out[0, src] = np.maximum(out[0, src], d_eta)  # (each cell once per direction: no ufunc.at needed)
        out[1, src] = np.maximum(out[1, src], turn.max(axis=1) / dist)
    return {"quotients": out, "largest": out.max(axis=1)}


class Certificate(NamedTuple):
    """What was checked and what was found, in SI units (the plan reply carries it:
    PlanResult.reply). Immutable, and built once per request on the hot path: a NamedTuple.
    The bound behind it: this module's docstring."""

    ok: bool
    samples: int  # exact samples (0 when certified cells covered the whole path)
    spacing: float  # rad, largest joint-space (L2) spacing between consecutive exact samples
    min_eta: float  # at the samples, and the lower bounds of the certified cells passed
    min_clearance_mm: float  # likewise
    continuous_clearance_mm: float  # lower bound over the whole continuous motion
    fcl_min_clearance_mm: float | None  # FCL at the closest exact sample; None: no FCL check needed
    max_sigma_j: float
    failure: str | None = None
    failure_at: list[float] | None = None  # rad, the state that failed
    cells: int = 0  # certified cells the path runs through
    exact_parts: int = 0  # parts sent to the exact certifier
    by_cells: float = 0.0  # share of the L2 length certified by cells
    tube_radius: float = 0.0  # rad, the largest execution-tube radius certified around the path (0: the line alone)


def certifier_flat(certifier: Certifier, screen: GridScreen) -> tuple[np.ndarray, np.ndarray]:
    """The certifier's constants and small index arrays as kernels.certify_request reads them
    (kernels/request.py: CF_FIXED, CI_FIXED, _certifier_params): cf (float64) and ci (int64)."""
    a, cm = certifier.aspect, certifier.checker.collision
    head_f = [
        *np.asarray(a.lower, dtype=float),
        1.0 / a.resolution,
        CLEARANCE_CUTOFF_MM,
        SIGMA_SAFETY,
        certifier.eta_near,
        ETA_FINE_STEP,
        MIN_STEP,
        MAX_STEP,
        certifier.margin + FCL_WINDOW_MM,
    ]
    seg_offset = certifier.kernels.seg_offset
    n_rows = len(cm.row_pair)
    head_i = [NEWTON_ITERS, MAX_SAMPLES, n_rows, len(seg_offset), *a.shape, *screen.lo, *screen.hi, *screen.strides]
    if len(head_f) != CF_FIXED or len(head_i) != CI_FIXED or certifier.pair_coef.shape != (len(cm.pairs), 4):
        raise ValueError("the certifier does not match the flat layout of kernels/request.py")
    cf = np.concatenate([head_f, certifier.pair_coef.ravel(), cm.row_radii]).astype(float)
    ci = np.concatenate(
        [
            head_i,
            NEIGHBOUR_OFFSETS.astype(np.int64).ravel(),
            seg_offset,
            cm.seg_solid,
            cm.row_pair,
            cm.row_seg_a,
            cm.row_seg_b,
        ]
    ).astype(np.int64)
    return cf, ci


class Certifier:
    """Dense exact re-check of piecewise-linear joint paths, refined where the bound needs it."""

    def __init__(self, checker: ValidityChecker, aspect: Aspect) -> None:
        self.checker = checker
        self.aspect = aspect
        cm = checker.collision
        self.pair_coef = np.ascontiguousarray(pair_joint_rate_coefficients(cm), dtype=float).reshape(-1, 4)
        self.margin = checker.geometry.margin_mm
        self.eta_near = ETA_NEAR_FACTOR * checker.geometry.eta_threshold
        self.kernels = Kernels(checker)
        a = aspect
        row_start = row_starts(a.cells, a.shape)  # kernels.cell_position's index (the grid seeds)
        self._seed_args = (
            np.ascontiguousarray(a.lower),
            1.0 / a.resolution,
            np.array(a.shape, dtype=np.int64),
            a.cells,
            row_start,
            np.ascontiguousarray(a.quats),
            NEIGHBOUR_OFFSETS.astype(np.int64),
        )
        # The certified cells as a blocked bit screen (screen.GridScreen: a couple of MB the
        # traversal finds in the CPU caches), with each block's smallest clearance and eta
        # bounds over its certified cells: lower bounds of every certified cell in it.
        # Made once per grid and its bounds (planner/derived.py), keyed by the bounds too.
        screen = GridScreen(a, cells=lambda: a.cells[a.certified], name="certified", depends=(a.certified,))

        def block_bounds() -> dict[str, np.ndarray]:
            cert = a.cells[a.certified]
            blocks = screen.blocks_of(cert)
            out = {k: np.full(screen.n_blocks, np.inf, dtype=np.float32) for k in ("clear", "eta")}
            np.minimum.at(out["clear"], blocks, a.clear_lb[a.certified])
            np.minimum.at(out["eta"], blocks, a.eta_lb[a.certified])
            return out

        bounds = load_or_make(a, "certified-block-bounds", block_bounds, a.certified, a.clear_lb, a.eta_lb)
        block_clear, block_eta = bounds["clear"], bounds["eta"]
        self._cell_args = (
            np.ascontiguousarray(a.lower),
            1.0 / a.resolution,
            screen.lo,
            screen.hi,
            screen.strides,
            screen.flat,
            block_clear,
            block_eta,
        )
        self.use_cells = True  # False: everything goes to the exact certifier (for comparisons)
        self.merge_gap = MERGE_GAP
        # certify_request's arguments after (wp, use_cells, merge_gap), built once.
        cf, ci = certifier_flat(self, screen)
        self._request_args = (
            screen.flat,
            block_clear,
            block_eta,
            a.cells,
            row_start,
            np.ascontiguousarray(a.quats),
            *self.kernels.flat,
            cf,
            ci,
        )

    def seeds(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Platform-rotation seeds of states from the aspect grid (Aspect.seeds, compiled)."""
        return grid_seeds(np.ascontiguousarray(q, dtype=float), *self._seed_args)

    def check_ends(
        self, ends: np.ndarray, screen: GridScreen, start: bool = True, goal: bool = True
    ) -> list[list[int]]:
        """The exact check of the start (ends[0]) and goal (ends[1], if any) where asked,
        seeded from the aspect grid, and for every row whether screen holds its cell, in one
        compiled call (kernels.check_ends): [found (Aspect.touches), reason bits
        (validity.py's), inside], one list per figure, one entry per row (a row not checked:
        found, no reasons). The kernel checks a leading run of rows: a goal without its start
        is not asked for (Planner.validate defers the start only behind a known goal)."""
        if goal and not start:
            raise ValueError("check_ends checks the goal only together with the start")
        n_check = (1 + (goal and len(ends) > 1)) if start else 0
        return check_ends(ends, n_check, *self._seed_args, *self.kernels.flat, NEWTON_ITERS, *screen.args).tolist()

    def _fail(self, n: int, why: str, q: np.ndarray | None, cover: tuple = (0, 0, 0.0)) -> Certificate:
        at = None if q is None else np.asarray(q, dtype=float).tolist()
        nan = math.nan
        return Certificate(False, n, nan, nan, nan, nan, nan, nan, why, at, *cover)

    def compile(self, q: np.ndarray, goal: np.ndarray, tube: bool = False) -> None:
        """Load (or compile) the certification kernel now, all of it (the cells' traversal,
        the exact certifier, the FCL rows: certify_request is one compiled function), so that
        no request's deadline pays for it; with `tube`, the tube's bounds too."""
        self.certify(np.vstack([q, goal]))
        if tube:
            self.certify(np.vstack([q, goal]), np.array([0.0, math.radians(0.1)]))

    def certify(self, waypoints: np.ndarray, tube: float | np.ndarray | None = None) -> Certificate:
        """Certified cells where the path runs through them, the exact certifier elsewhere.
        With `tube` (rad, one radius or one per waypoint), every state within that L2
        distance of the path is certified instead of the path alone: exact samples only,
        the full margin over the continuous motion (module docstring, the tube)."""
        return self._certify(waypoints, self.use_cells, tube)

    def certify_exact(self, waypoints: np.ndarray) -> Certificate:
        """The adaptive exact certifier on the whole polyline, FCL at its closest sample."""
        return self._certify(waypoints, False)

    @cached_property
    def tube_quotients(self) -> tuple[np.ndarray, np.ndarray]:
        """Per A3 cell, the largest difference quotients of eta and of the W_app pose angles
        to its 26 neighbours (2, n), and their largest over the grid (2,): the tube's bounds
        (kernels.certify._tube_bits). Made once per grid (planner/derived.py), in seconds."""
        arrays = load_or_make(self.aspect, "tube-quotients", lambda: tube_quotients(self.checker, self.aspect))
        # read-only, as when mapped from the cache: an array made in memory (a read-only cache
        # folder, as in a container) would otherwise be a new signature, compiled at the first move
        return _read_only(arrays["quotients"].view()), _read_only(arrays["largest"].view())

    def _certify(self, waypoints: np.ndarray, use_cells: bool, tube: float | np.ndarray | None = None) -> Certificate:
        """One compiled call (kernels.certify_request: the cells' traversal, the exact
        certifier on the parts it leaves, the rows FCL must see), then FCL on those rows."""
        wp = np.ascontiguousarray(waypoints, dtype=float).reshape(-1, 3)
        if len(wp) < 2:
            wp = np.vstack([wp, wp])
        if tube is None:
            rad, (lip, lip_max) = np.zeros(len(wp)), _NO_QUOTIENTS
        else:
            rad = np.ascontiguousarray(np.broadcast_to(np.asarray(tube, dtype=float), (len(wp),)))
            if not (np.all(np.isfinite(rad)) and np.all(rad >= 0)):
                raise ValueError("a tube radius must be finite and >= 0")
            lip, lip_max = self.tube_quotients
        out, rows, quats, mids = certify_request(wp, use_cells, self.merge_gap, *self._request_args, rad, lip, lip_max)
        (
            status,
            bits,
            n,
            max_h,
            min_eta,
            min_clear,
            cont,
            max_sigma,
            n_parts,
            n_cells,
            cell_clear,
            cell_eta,
            covered,
            length,
            *fail_q,
        ) = out[:17].tolist()
        n, n_parts, n_cells = int(n), int(n_parts), int(n_cells)
        radius = float(rad.max()) if tube is not None else 0.0
        by_cells = (min(1.0, covered / length) if length > 0 else float(n_cells > 0)) if use_cells else 0.0
        cover = (n_cells, n_parts, by_cells)
        if not n_parts:  # the whole path in certified cells: no forward kinematics at all
            return Certificate(
                True, 0, 0.0, cell_eta, cell_clear, cell_clear, None, math.nan, cells=n_cells, by_cells=by_cells
            )
        if status != 0:
            why = {
                1: ",".join(reason_names(int(bits))),
                2: "clearance_not_certifiable",
                3: "assembly_branch_jump",
                4: "sample_budget_exhausted",
                5: "outside_aspect_grid",
            }[int(status)]
            if radius > 0:
                why += f" (tube {math.degrees(radius):.3f} deg)"
            return self._fail(n, why, np.array(fail_q) if status != 4 else None, cover)
        fcl_min = None
        if len(rows):
            fcl_min = self._fcl_min(rows, quats, mids)
            # (with a tube, what the nearest pair may lose within it: the largest pair's pad)
            at = _radius_near(wp, rad, out[17:20]) if radius > 0 else 0.0
            need = self.margin + at * float(self._pad_rate(max_sigma))
            if fcl_min < need:
                why = (
                    reason_names(COLLISION)[0] + "_fcl" + (f" (tube {math.degrees(radius):.3f} deg)" if radius else "")
                )
                return self._fail(n, why, out[17:20], cover)
        return Certificate(
            True,
            n,
            max_h,
            min(min_eta, cell_eta),
            min(min_clear, cell_clear),
            min(cont, cell_clear),
            fcl_min,
            max_sigma,
            None,
            None,
            *cover,
            radius,
        )

    def _pad_rate(self, max_sigma: float) -> float:
        """mm per rad: the most any checked pair may approach for a state that far from the
        path in any direction (the kernel's per-pair pad, largest over the pairs)."""
        c = self.pair_coef
        m_any = max(1.0, SIGMA_SAFETY * max_sigma)
        return float(np.max(np.linalg.norm(c[:, :3], axis=1) + c[:, 3] * m_any))

    def _fcl_min(self, rows: np.ndarray, quats: np.ndarray, mids: np.ndarray) -> float:
        """FCL itself at the closest approach, on every capsule pair the kernel puts within
        margin + FCL_WINDOW_MM there: the one place where the numbers could decide. Where no
        pair comes that close, the kernel's distances (the same solids, held equal to FCL's
        by the tests) are millimetres clear of the margin and FCL is not asked. The state
        itself is not needed: the kernel placed the rows' capsules (quats, mids)."""
        return min(self.checker.collision.fcl_rows(None, None, rows.tolist(), (quats, mids)))
