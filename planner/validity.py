"""The one validity checker (paper eq. 2-3; docs/planning.md): joint box, W_app, mode m3, eta, clearance.

Everything that judges a state calls this object: the aspect builder in batches, the
planners, the certifier and the CLI. So a path is never judged by two different rules.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from planner.collision import CollisionModel
from planner.geometry import Geometry
from planner.kinematics import Kinematics

# Reason bits, in the order a state is tested.
JOINT_BOX = 1
NO_ASSEMBLY = 2
WRONG_MODE = 4
OUTSIDE_WORKSPACE = 8
SINGULAR = 16
COLLISION = 32
REASON_NAMES = {
    JOINT_BOX: "outside_joint_box",
    NO_ASSEMBLY: "no_assembly",
    WRONG_MODE: "wrong_working_mode",
    OUTSIDE_WORKSPACE: "outside_workspace",
    SINGULAR: "singular",
    COLLISION: "self_collision",
}


def reason_names(bits: int) -> list[str]:
    return [name for bit, name in REASON_NAMES.items() if bits & bit]


@dataclass
class StateReport:
    """Why a single state is or is not valid, with its numbers (radians / mm)."""

    q: np.ndarray
    valid: bool
    reasons: list[str]
    eta: float
    clearance_mm: float
    closest_pair: tuple[str, str] | None
    mode: int
    pose: np.ndarray | None  # ZXZ, rad
    rotation: np.ndarray | None = field(default=None, repr=False)


@dataclass
class BatchEvaluation:
    """Vectorised result: per-state reason bits and the numbers behind them."""

    reasons: np.ndarray  # int bits, 0 = valid
    eta: np.ndarray
    clearance_mm: np.ndarray
    pose: np.ndarray
    sigma_max: np.ndarray | None = None  # largest singular value of J
    pair_clearance_mm: np.ndarray | None = None  # (N, n_pairs) when asked for

    @property
    def valid(self) -> np.ndarray:
        return self.reasons == 0


class ValidityChecker:
    """Q is valid iff in the joint box, assembled, in the operating mode, its pose in W_app,
    eta >= eta_thr and clearance >= margin."""

    def __init__(
        self, geometry: Geometry, kinematics: Kinematics | None = None, collision: CollisionModel | None = None
    ):
        self.geometry = geometry
        self.kin = kinematics or Kinematics(geometry)
        self.collision = collision or CollisionModel(geometry, self.kin)

    def in_joint_box(self, q: np.ndarray) -> np.ndarray:
        q = np.atleast_2d(q)
        return np.all((q >= self.geometry.joint_lower) & (q <= self.geometry.joint_upper), axis=-1)

    def in_workspace(self, pose: np.ndarray) -> np.ndarray:
        pr = self.kin.relative_pose(pose)
        g = self.geometry
        return np.all((pr >= g.workspace_lower - 1e-12) & (pr <= g.workspace_upper + 1e-12), axis=-1)

    def evaluate(
        self,
        q: np.ndarray,
        r: np.ndarray,
        assembled: np.ndarray | None = None,
        exact_clearance: bool = False,
        clearance_cutoff: float | None = None,
        per_pair: bool = False,
    ) -> BatchEvaluation:
        """Batch check of states whose platform rotations are known (numpy collision model).

        Clearance is exact below a cutoff and a lower bound above it unless
        `exact_clearance`; validity is exact either way.
        """
        q = np.atleast_2d(np.asarray(q, dtype=float))
        r = np.asarray(r, dtype=float).reshape(-1, 3, 3)
        g = self.geometry
        reasons = np.zeros(len(q), dtype=np.int64)
        reasons[~self.in_joint_box(q)] |= JOINT_BOX
        if assembled is not None:
            reasons[~assembled] |= NO_ASSEMBLY
        eta, sigma_max, b = self.kin.dexterity(q, r)
        reasons[~np.all(np.sign(b) == g.mode_signs[g.operating_mode - 1], axis=-1)] |= WRONG_MODE
        pose = self.kin.pose(r)
        reasons[~self.in_workspace(pose)] |= OUTSIDE_WORKSPACE
        reasons[eta < g.eta_threshold] |= SINGULAR
        clearance = np.full(len(q), np.nan)
        pair_clear = np.full((len(q), len(self.collision.pairs)), np.nan) if per_pair else None
        # Collision only where everything else holds: the expensive test last.
        todo = np.flatnonzero(reasons == 0) if not exact_clearance else np.arange(len(q))
        if len(todo):
            cutoff = (
                np.inf
                if exact_clearance
                else (clearance_cutoff if clearance_cutoff is not None else g.margin_mm + 25.0)
            )
            pc = self.collision.clearance(q[todo], r[todo], cutoff=cutoff, per_pair=True)
            clearance[todo] = pc.min(axis=1) if pc.shape[1] else np.inf
            if pair_clear is not None:
                pair_clear[todo] = pc
            reasons[todo[clearance[todo] < g.margin_mm]] |= COLLISION
        return BatchEvaluation(reasons, eta, clearance, pose, sigma_max, pair_clear)

    def assemble(self, q: np.ndarray, seed: np.ndarray | None = None) -> tuple[np.ndarray | None, int]:
        """Platform rotation for one Q in the operating mode: from a seed (continuation) or
        by full forward kinematics. Returns (R or None, mode)."""
        q = np.asarray(q, dtype=float).reshape(3)
        if seed is not None:
            r, ok = self.kin.fk_newton(q[None], np.asarray(seed).reshape(1, 3, 3))
            if ok[0]:
                return r[0], int(self.kin.modes(q[None], r)[0])
        sol = self.kin.fk_mode(q, self.geometry.operating_mode)
        if sol is None:
            sols = self.kin.fk_all(q)
            return (sols[0].rotation, sols[0].mode) if sols else (None, 0)
        return sol.rotation, sol.mode

    def check(self, q: np.ndarray, seed: np.ndarray | None = None) -> StateReport:
        """Exact check of one state: forward kinematics, eta, FCL clearance."""
        q = np.asarray(q, dtype=float).reshape(3)
        if not np.all(np.isfinite(q)):
            raise ValueError("joint values must be finite")
        bits = 0 if self.in_joint_box(q)[0] else JOINT_BOX
        r, mode = self.assemble(q, seed)
        if r is None:
            return StateReport(q, False, reason_names(bits | NO_ASSEMBLY), 0.0, math.nan, None, 0, None)
        ev = self.evaluate(q[None], r[None], exact_clearance=True)
        bits |= int(ev.reasons[0])
        clearance, pair = self.collision.fcl_clearance(q, r)
        bits &= ~COLLISION
        if clearance < self.geometry.margin_mm:
            bits |= COLLISION
        return StateReport(q, bits == 0, reason_names(bits), float(ev.eta[0]), clearance, pair, mode, ev.pose[0], r)
