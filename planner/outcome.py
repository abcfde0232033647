"""A plan request as the planner takes it, and its outcome: the certified path with its
lengths, times and certificate, or a structured error; `reply()` is the wire form."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from planner.certify import Certificate, Certifier
from planner.planners import Path
from planner.polyline import path_lengths
from schemas import messages as wire


@dataclass
class PlanRequest:
    q0: np.ndarray  # rad
    qf: np.ndarray | None = None  # rad; None = home Q_C
    planner: str = "auto"
    metric: str = "length"
    timeout: float = 1.0  # s, for the whole request
    seed: int | None = None  # None: derived from q0 and qf, so a request is reproducible

    @classmethod
    def of(cls, msg: wire.PlanRequestMsg, q0: np.ndarray) -> PlanRequest:
        """The request a wire query asks for, from q0 (the query's own, or the caller's
        default when it gives none)."""
        qf = None if msg.qf is None else np.asarray(msg.qf)
        return cls(np.asarray(q0), qf, msg.planner, msg.metric, msg.timeout, msg.seed)


@dataclass
class PlanError:
    code: str
    message: str
    nearest_valid: list[float] | None = None  # rad: for an end outside A3, the nearest A3 cell's centre


@dataclass
class PlanResult:
    ok: bool
    waypoints: np.ndarray | None = None  # (K, 3) rad
    morphology: str | None = None  # schemas.names.MORPHOLOGIES
    length_l2: float = math.nan  # rad
    length_linf_sum: float = math.nan  # rad; sum of per-segment max joint travel (motion time)
    search_ms: float = math.nan
    certify_ms: float = math.nan
    wall_ms: float = math.nan  # the whole request: validation, search, certification
    certificate: Certificate | None = None
    error: PlanError | None = None
    attempts: int = 0

    @classmethod
    def certified(
        cls,
        wp: np.ndarray,
        morphology: str,
        cert: Certificate,
        search_ms: float,
        certify_ms: float,
        wall_ms: float,
        attempts: int,
    ) -> PlanResult:
        """A certified path's outcome, its lengths from its waypoints."""
        l2, linf = path_lengths(wp)
        return cls(True, wp, morphology, l2, linf, search_ms, certify_ms, wall_ms, cert, attempts=attempts)

    def reply(self) -> wire.PlanReply | wire.ErrorReply:
        """The outcome as the planner service sends it and `qspm plan` prints it (SI units)."""
        if not self.ok:
            assert self.error is not None
            e = self.error
            return wire.ErrorReply(error=wire.ErrorInfo(e.code, e.message, e.nearest_valid))
        c = self.certificate
        certificate = wire.Certificate(
            samples=c.samples,
            spacing=c.spacing,
            min_eta=c.min_eta,
            min_clearance_mm=c.min_clearance_mm,
            continuous_clearance_mm=c.continuous_clearance_mm,
            fcl_min_clearance_mm=c.fcl_min_clearance_mm,
            cells=c.cells,
            exact_parts=c.exact_parts,
            by_cells=min(1.0, c.by_cells),
            tube=c.tube_radius,
        )
        return wire.PlanReply(
            waypoints=self.waypoints.tolist(),
            morphology=self.morphology,
            length=self.length_l2,
            length_linf_sum=self.length_linf_sum,
            search_ms=self.search_ms,
            certify_ms=self.certify_ms,
            wall_ms=self.wall_ms,
            certificate=certificate,
        )


def failure(code: str, message: str, nearest_valid: list[float] | None = None) -> PlanResult:
    return PlanResult(False, error=PlanError(code, message, nearest_valid))


class PlanTimer:
    """Search and certification time of one request (one instance per call: thread-safe)."""

    def __init__(self, certifier: Certifier) -> None:
        self.t0 = time.perf_counter()
        self.search_s = self.certify_s = 0.0
        self.attempts = 0
        self.certifier = certifier

    def certify(self, path: Path) -> Certificate:
        self.attempts += 1
        t = time.perf_counter()
        cert = self.certifier.certify(path.waypoints)
        self.certify_s += time.perf_counter() - t
        return cert

    def result(self, path: Path, cert: Certificate) -> PlanResult:
        wall = (time.perf_counter() - self.t0) * 1e3
        return PlanResult.certified(
            path.waypoints, path.morphology, cert, self.search_s * 1e3, self.certify_s * 1e3, wall, self.attempts
        )


def with_step(found: PlanResult, wp: np.ndarray, morphology: str, cert: Certificate, t0: float) -> PlanResult:
    """found, with the path and tube certificate of its tube step (and that step's time)."""
    extra = (time.perf_counter() - t0) * 1e3
    return PlanResult.certified(
        wp, morphology, cert, found.search_ms, found.certify_ms + extra, found.wall_ms + extra, found.attempts + 1
    )
