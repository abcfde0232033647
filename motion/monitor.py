"""Watching a running move: each measured state against the predicted curve at the instant it
was taken, and the drives' torques against their limit. A verdict is a `Trip`; the caller
decides how the device stops (the motor service's stop arbiter).

`check` only reads, so the motor service's stop thread may ask it at every reading as it
arrives while the control cycle runs the move; `record` is the control cycle's own check,
which also keeps the largest deviation seen."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from motion.budget import RadiusBudget, deviation
from motion.compile import CertifiedMove
from motion.runner import MoveRunner
from planner.polyline import distance_to_polyline

TORQUE_LIMIT_SHARE = 0.98  # a drive whose torque reads this share of its limit or more is at its limit


@dataclass(frozen=True)
class Trip:
    """Why a running move must stop: TUBE_EXCEEDED (the measured state left the monitor's
    limit) or INTERFERENCE (a drive at its torque limit too long), and the deviation then (rad)."""

    message: str
    code: str
    deviation: float = 0.0


class TorqueRule:
    """Whether a drive has sat at its torque limit for `hold_s` of the running move: fed with
    the control cycle's torque readings (motor side, mNm), counted again from each move's start."""

    def __init__(self, torque_max_mNm: float, hold_s: float) -> None:
        self.limit_mNm, self.hold_s = TORQUE_LIMIT_SHARE * torque_max_mNm, hold_s
        self._since: float | None = None
        self._joint = -1

    def restart(self) -> None:
        """A reading at the limit from before a move is not the move's."""
        self._since, self._joint = None, -1

    def reading(self, torques_mNm, stamp: float) -> None:
        at = [j for j in range(3) if abs(float(torques_mNm[j])) >= self.limit_mNm]
        if not at:
            self._since, self._joint = None, -1
        else:
            self._since, self._joint = (self._since if self._since is not None else stamp), at[0]

    def verdict(self, move_id: str, now: float) -> Trip | None:
        if self._since is None or now - self._since < self.hold_s:
            return None
        why = f"move {move_id}: drive {self._joint + 1} at its torque limit for {now - self._since:.2f} s"
        return Trip(why, "INTERFERENCE")


class MoveMonitor:
    """The running move's deviation from its predicted curve, held to its limits."""

    def __init__(self, move: CertifiedMove, runner: MoveRunner, budget: RadiusBudget | None) -> None:
        self.move, self.runner, self.budget = move, runner, budget
        self.deviation_max = 0.0  # rad: the largest seen by the control cycle (and by a trip it was told)

    def deviation(self, q: np.ndarray, stamp: float) -> float:
        """How far the reading is from the predicted curve at the reading's instant (with a
        budget; else from the certified curve anywhere)."""
        ex = self.move.execution
        if self.budget is None:
            return distance_to_polyline(q, ex.curve)
        t = self.runner.t_pred(stamp)
        if ex.streamed:  # each joint as if its targets had gone out with the set's mean
            offsets = self.runner.stream_offsets
            q = q + np.array([np.interp(t, ex.t, ex.v[:, j]) for j in range(3)]) * offsets
        return deviation(ex, t, q, self.budget.window)

    def limit(self) -> float:
        """The monitor's limit on the running segment (rad; the runner's index read once)."""
        limits = self.move.monitor_limits
        return float(limits[min(self.runner.index, len(limits) - 1)])

    def check(self, q: np.ndarray, stamp: float, now: float) -> Trip | None:
        """The verdict on one reading, without changing anything (safe from any thread)."""
        return None if self.budget is None else self._verdict(self.deviation(q, stamp), now)

    def record(self, q: np.ndarray, stamp: float, now: float) -> Trip | None:
        """The control cycle's check: the verdict, and the largest deviation kept."""
        dev = self.deviation(q, stamp)
        self.deviation_max = max(self.deviation_max, dev)
        return None if self.budget is None else self._verdict(dev, now)

    def _verdict(self, dev: float, now: float) -> Trip | None:
        limit = self.limit()
        return None if dev <= limit else Trip(self._message(dev, limit, now), "TUBE_EXCEEDED", dev)

    def told(self, trip: Trip) -> None:
        """A trip found elsewhere (the stop thread's check) counts in the largest deviation."""
        self.deviation_max = max(self.deviation_max, trip.deviation)

    def _message(self, dev: float, limit: float, now: float) -> str:
        sent_at = self.runner.sent_at
        since = "" if sent_at is None else f", {now - sent_at:.2f} s after its targets went out"
        return (
            f"move {self.move.move_id}: the measured state is {math.degrees(dev):.3f} deg from the predicted curve "
            f"(limit {math.degrees(limit):.3f} deg; segment {self.runner.index + 1} of "
            f"{len(self.move.execution.segments)}{since})"
        )
