"""Compiling a move: from a requested path and the measured state to the curve the drives will
trace, certified in its execution tube, or a refusal that says why.

The ladder of choices, first certified wins: the requested strategy, then (`smooth`) the same
stream resting at its via points, then `synchronized`; each in its execution tube. A start
with no room for a tube (the device left at ∂A3, from where a reset must still work) tries the
tube from each of START_ZONES after the start, and last the curve alone. Without a radius
budget the curve alone is certified."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from drivers.sc040b import Limits
from motion.budget import START_ZONES, RadiusBudget
from motion.model import Execution, Motion
from motion.prediction import plan_execution

START_TOLERANCE = math.radians(1.0)  # a path must start within this of the measured state


@dataclass(frozen=True)
class Drives:
    """What compiling and running a move needs of the device: the drives' ramp limits and gear
    ratio, the motion model the prediction runs, and the radius budget of the execution tube
    (None: the curve alone is certified and the deviation only reported)."""

    limits: Limits
    gear_ratio: float
    motion: Motion
    budget: RadiusBudget | None


@dataclass(frozen=True)
class CertifiedMove:
    """A move the drives may run: its execution, the radius it is certified in, from how far
    after the start (a start at ∂A3), the monitor's limit on each segment, and what the state
    message says about the choice made."""

    move_id: str
    execution: Execution
    tolerance: float  # rad: a goal counts as reached within this (L-inf)
    radius: float  # rad: the execution tube certified around the curve (0: the curve alone)
    tube_from: float  # rad from the start where the certified tube begins
    monitor_limits: np.ndarray | None  # rad per segment (RadiusBudget.limits_for); None without a budget
    notice: str | None

    @property
    def strategy(self) -> str:
        return self.execution.strategy


@dataclass(frozen=True)
class MoveRefused:
    code: str
    message: str


Certify = Callable[[np.ndarray, np.ndarray | None], object]  # (waypoints, radii) -> .ok, .failure


def compile_move(
    move_id: str,
    waypoints: np.ndarray,
    strategy: str,
    tolerance: float,
    q: np.ndarray,
    drives: Drives,
    certify: Certify,
) -> CertifiedMove | MoveRefused:
    """The certified move for a path from the measured state q, or why there is none."""
    wp = np.asarray(waypoints, dtype=float)
    if np.linalg.norm(wp[0] - q) > START_TOLERANCE:
        return MoveRefused("START_MISMATCH", "the path does not start at the measured state")
    ex, radius, zone, failures = _first_certified(q, wp, strategy, tolerance, drives, certify)
    if ex is None:
        return MoveRefused("PATH_NOT_CERTIFIED", f"path refused: {'; '.join(failures)}")
    notes = []
    if ex.strategy != strategy:
        notes.append(f"the {strategy} curve is not certified: executing {ex.strategy}")
    if drives.budget is not None and radius == 0.0:
        notes.append("the start has no room for a tube (at ∂A3): certified along the curve only")
    elif zone:
        notes.append(
            f"the start has no room for a tube (at ∂A3): in its execution tube from {math.degrees(zone):.0f} deg "
            "after the start, on its curve alone before"
        )
    if failures:
        notes.append(f"({'; '.join(failures)})")
    limits = None if drives.budget is None else drives.budget.limits_for(ex)
    return CertifiedMove(move_id, ex, tolerance, radius, zone, limits, " ".join(notes) or None)


def _name(choice: tuple) -> str:
    """A (strategy, blend) candidate as the notice says it."""
    strategy, blend = choice
    return f"{strategy} resting at via points" if blend == 0.0 else strategy


def _first_certified(q: np.ndarray, wp: np.ndarray, strategy: str, tolerance: float, drives: Drives, certify):
    """(execution, tube radius, distance from the start where the tube begins, why each earlier
    choice failed), or (None, 0, 0, every failure)."""
    failures: list[str] = []
    resting = [(strategy, 0.0)] if strategy == "smooth" else []  # (strategy, blend)
    strategies = tuple(dict.fromkeys([(strategy, None), *resting, ("synchronized", None)]))
    predicted: dict[tuple, Execution] = {}  # each candidate's curve predicted once, when first needed
    budget = drives.budget

    def execution(choice: tuple) -> Execution:
        if choice not in predicted:
            s, blend = choice
            predicted[choice] = plan_execution(
                q, wp, s, drives.limits, drives.gear_ratio, tolerance, drives.motion, blend=blend
            )
        return predicted[choice]

    def curve_alone():
        for choice in strategies:
            ex = execution(choice)
            cert = certify(ex.curve, None)
            if cert.ok:
                return ex, 0.0, 0.0, failures
            failures.append(f"{_name(choice)} curve: {cert.failure}")
        return None, 0.0, 0.0, failures

    def in_tube(zone: float):
        for choice in strategies:
            ex = execution(choice)
            tube_wp, radii = budget.tube_for(ex, drives.gear_ratio, start_exempt=zone)
            cert = certify(tube_wp, radii)
            if cert.ok:
                return ex, float(radii.max()), zone, failures
            where = f" from {math.degrees(zone):.0f} deg" if zone else ""
            failures.append(f"{_name(choice)}{where}: {cert.failure}")
        return None

    if budget is None:
        return curve_alone()
    if (found := in_tube(0.0)) is not None:
        return found
    if certify(q[None, :], np.array([budget.room])).ok:
        return None, 0.0, 0.0, failures  # a start with room: its curve runs in its tube or not at all
    for zone in START_ZONES:
        if (found := in_tube(zone)) is not None:
            return found
    return curve_alone()
