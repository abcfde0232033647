"""Running a certified move: which targets go to the drives at each control cycle, and the
prediction's clock that the monitor reads each measurement against.

`paper` and `synchronized` send one segment at a time (its ramp registers, then its three
targets back to back) and switch when every joint is within the tolerance of the segment's
goal; `synchronized`, and every move at its last goal, waits for every drive to report its
target reached. `smooth` streams one set of targets every stream period on the runner's
clock from its first set. The runner only decides: the caller carries the writes out and says
when the targets reached the drives (`targets_out`), which starts the prediction's clock."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.bus_ops import BusOp, Write
from drivers.drive_model import quick_stop_decel, ramp_limits
from drivers.sc040b import Limits
from motion.compile import CertifiedMove
from motion.model import Segment

STREAM_OFFSET_SETS = 3  # a joint's lateness on the bus, averaged over this many sets (the servo's memory)


class RampRegisters:
    """Each drive's ramp registers as last written, so a move writes only those that change."""

    def __init__(self) -> None:
        self._ramps: list[tuple[int, int] | None] = [None] * 3

    def configured(self, limits: Limits) -> None:
        """What `configure` writes: Table A3's ramps on every drive."""
        self._ramps = [(limits.ramp_speed_raw, limits.ramp_accel_raw)] * 3

    def braking_time(self, limits: Limits, gear_ratio: float) -> float:
        """The longest a quick stop takes: from each drive's ramp speed at its ramp's
        deceleration, as last written (Table A3's where none was)."""
        out = 0.0
        for ramp in self._ramps:
            speed_raw, accel_raw = ramp if ramp is not None else (limits.ramp_speed_raw, limits.ramp_accel_raw)
            v, _, dec = ramp_limits(speed_raw, accel_raw, accel_raw, gear_ratio)
            out = max(out, v / quick_stop_decel(dec))
        return out

    def writes(self, speed_raw, accel_raw) -> list[Write]:
        out = []
        for j in range(3):
            ramp = (speed_raw[j], accel_raw[j])
            if self._ramps[j] != ramp:
                out.append(Write(BusOp.RAMP, j, ramp))
                self._ramps[j] = ramp
        return out


@dataclass
class RunStats:
    """How the targets went out (the motor service's `move_ended` line)."""

    targets_after: float = 0.0  # the latest a segment's targets went out after the cycle that sent them (s)
    target_skew: float = 0.0  # the widest spread of one set's three targets on the bus (s)
    stream_late: float = 0.0  # `smooth`: the latest a set of targets went out after it was due (s)
    stream_skipped: int = 0  # `smooth`: sets never sent, a later one due first (a late cycle)
    offset_residual: float = 0.0  # `smooth`: the most a set's own offsets differed from those the monitor used (s)


class MoveRunner:
    """The targets of one certified move, cycle by cycle, on the caller's clock."""

    def __init__(self, move: CertifiedMove, ramps: RampRegisters) -> None:
        self.move, self.ramps = move, ramps
        self.index = 0  # the segment being run
        self.sent = False  # the running segment's (or the stream's first) targets decided
        self.sent_at: float | None = None  # when they reached the drives (the prediction's clock starts there)
        self.streamed = -1  # `smooth`: the last streamed target sent
        self.at_last = False  # within tolerance of a goal where the drives must come to rest
        self.done = False
        self.stats = RunStats()
        # `smooth`: how late each joint's targets reached its drive against the set's mean (s),
        # averaged over the last sets: the monitor reads each joint that much behind its curve.
        # Replaced whole, never changed in place: another thread's monitor check reads it.
        self.stream_offsets = np.zeros(3)
        self._offset_history: list[np.ndarray] = []

    @property
    def wants_drive_status(self) -> bool:
        """Whether the next cycle needs to know if every drive reached its target."""
        return self.at_last

    def targets(self, now: float, q: np.ndarray, drives_reached: bool | None) -> list[Write]:
        """This cycle's writes for the reading q; `done` once the move has ended at its goal."""
        ex = self.move.execution
        if ex.streamed:
            return self._stream(now, q, drives_reached)
        seg = ex.segments[self.index]
        writes: list[Write] = []
        if not self.sent:
            writes = self._segment_writes(seg)
            self.sent, self.sent_at = True, now
        self.at_last = False
        if np.max(np.abs(q - seg.goal)) <= self.move.tolerance:
            last = self.index + 1 == len(ex.segments)
            if (last or ex.rest_at_via_points) and not drives_reached:
                self.at_last = True  # wait for every drive to report its target reached
            elif last:
                self.done = True
            else:
                self.index += 1
                self.sent, self.sent_at = False, None  # the next segment's clock starts when its targets go out
        return writes

    def _stream(self, now: float, q: np.ndarray, drives_reached: bool | None) -> list[Write]:
        """`smooth`: the targets due by now from the stream's start (every drive's ramp put at
        the stream's with its first set); done once the last target is out and every drive
        reports it reached."""
        ex = self.move.execution
        writes: list[Write] = []
        if not self.sent:
            speed_raw, accel_raw = ex.stream_ramp_raw
            writes = self.ramps.writes((speed_raw,) * 3, (accel_raw,) * 3)
            self.sent, self.sent_at = True, now
        last = len(ex.stream) - 1
        i = min(int((now - self.sent_at) / ex.stream_period), last)
        if i > self.streamed:
            writes += [Write(BusOp.MOVE_TO, j, (float(ex.stream[i, j]),)) for j in range(3)]
            self.stats.stream_late = max(self.stats.stream_late, now - self.sent_at - i * ex.stream_period)
            self.stats.stream_skipped += i - self.streamed - 1
            self.streamed = i
            self.index = int(ex.stream_segment[i])
        self.at_last = False
        if i == last and np.max(np.abs(q - ex.stream[last])) <= self.move.tolerance:
            if drives_reached:
                self.done = True
            else:
                self.at_last = True
        return writes

    def _segment_writes(self, seg: Segment) -> list[Write]:
        """Ramp registers that change, then the three targets back to back: the drives start
        within a few milliseconds of each other, as the predicted curve assumes."""
        writes = self.ramps.writes(seg.speed_raw, seg.accel_raw)
        return writes + [Write(BusOp.MOVE_TO, j, (float(seg.goal[j]),)) for j in range(3)]

    def targets_out(self, instants: list[float]) -> None:
        """When the targets a cycle sent reached the drives (one instant per target). A
        segment's clock starts at their mean, and a stream's at its first set's: the cycle
        that decided them stamped an estimate, and the ramp registers written before them (up
        to six exchanges for `synchronized`) put the drives' start a few tens of ms later."""
        if not instants or self.sent_at is None:
            return
        ex, stats = self.move.execution, self.stats
        stats.target_skew = max(stats.target_skew, max(instants) - min(instants))
        if ex.streamed and len(instants) == 3:
            offsets = np.asarray(instants) - float(np.mean(instants))
            stats.offset_residual = max(stats.offset_residual, float(np.max(np.abs(offsets - self.stream_offsets))))
            self._offset_history = (self._offset_history + [offsets])[-STREAM_OFFSET_SETS:]
            self.stream_offsets = np.mean(self._offset_history, axis=0)
        if ex.streamed and self.streamed != 0:
            return  # later sets run on the first one's clock (their lateness is stream_late)
        mean = float(np.mean(instants))
        stats.targets_after = max(stats.targets_after, mean - self.sent_at)
        self.sent_at = mean

    def t_pred(self, stamp: float) -> float:
        """The prediction's instant for a reading at `stamp`: a stream's one clock from its
        first targets; a segment's clock from its own targets, held within its span (the
        runner switches when the device arrives, which the prediction only estimates). Reads
        each field once: another thread may ask while the control cycle moves on."""
        ex = self.move.execution
        index, sent_at = self.index, self.sent_at
        elapsed = 0.0 if sent_at is None else stamp - sent_at
        if ex.streamed:
            return min(max(elapsed, 0.0), float(ex.t[-1]))
        start = ex.segment_start(index)
        end = ex.segment_start(index + 1) if index + 1 < len(ex.segments) else float(ex.t[-1])
        return min(max(start + elapsed, start), end)

    def summary(self) -> dict:
        """How the targets went out (ms), as the motor service's `move_ended` line says it."""
        st = self.stats
        said = {
            "targets_after_ms_max": round(st.targets_after * 1e3, 2),
            "target_skew_ms_max": round(st.target_skew * 1e3, 2),
        }
        if self.move.execution.streamed:
            said |= {
                "stream_late_ms_max": round(st.stream_late * 1e3, 2),
                "stream_sets_skipped": st.stream_skipped,
                "stream_offset_ms_max": round(float(np.max(np.abs(self.stream_offsets))) * 1e3, 2),
                "stream_offset_residual_ms_max": round(st.offset_residual * 1e3, 2),
            }
        return said

    def setpoint(self, stamp: float) -> np.ndarray:
        """Where the predicted curve is at `stamp` (rad, joint side): the state the monitor
        holds the reading to (CRTK setpoint_js)."""
        ex, t = self.move.execution, self.t_pred(stamp)
        return np.array([np.interp(t, ex.t, ex.q[:, j]) for j in range(3)])
