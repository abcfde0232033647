"""Every stop the motor service makes between two control cycles, decided in one place.

Three sources stop the drives outside the control cycle: an e-stop (its quick stop written by
the stop thread as soon as it arrives), the encoder watchdog (the feed went stale while the
drives were enabled) and the move monitor (a reading left its running move's tube, or a
drive sat at its torque limit). Each puts its verdict here; the control cycle, and the
handling of a target the bus refused because a quick stop had latched meanwhile, take every
pending verdict here, in one order (PRIORITY): the first one taken is the cause the state
reports, and the others then change nothing. One lock covers a stop's quick stop and its
verdict, so a refusal that comes from that quick stop always finds the verdict beside it."""

from __future__ import annotations

import threading
from collections.abc import Callable

from schemas.messages import Estop
from services.motor_events import TubeStop, WatchdogStop

Stop = Estop | WatchdogStop | TubeStop

# (kind, the cause it reports, why it comes there): the first pending one is the cause
PRIORITY: tuple[tuple[type, str, str], ...] = (
    (Estop, "ESTOP", "an operator's or a supervisor's e-stop overrides every other cause"),
    (WatchdogStop, "STALE_STATE", "with a stale feed no other verdict on the device's state is to be trusted"),
    (TubeStop, "TUBE_EXCEEDED / INTERFERENCE", "the move monitor's verdict on a fresh reading"),
)
ORDER = tuple(kind for kind, _, _ in PRIORITY)


class StopArbiter:
    """The pending stops, at most one of each kind (the first: it is the cause)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._pending: dict[type, Stop] = {}

    def put(self, stop: Stop) -> bool:
        """A verdict whose quick stop follows (an e-stop's); False if one of its kind waits."""
        with self._lock:
            return self._put(stop)

    def stop(self, kind: type, quick_stop: Callable[[], None], verdict: Callable[[], Stop]) -> bool:
        """Quick-stop and put the verdict as one step, unless a stop of this kind is pending
        already (two threads saw the same trip): False then, and nothing written."""
        with self._lock:
            if kind in self._pending:
                return False
            quick_stop()
            return self._put(verdict())

    def _put(self, stop: Stop) -> bool:
        kind = type(stop)
        if kind not in ORDER:
            raise TypeError(f"not a stop: {stop!r}")
        if kind in self._pending:
            return False
        self._pending[kind] = stop
        return True

    def take(self) -> list[Stop]:
        """Every pending stop in PRIORITY order, and none left (waits for a stop being made)."""
        with self._lock:
            out = [self._pending.pop(kind) for kind in ORDER if kind in self._pending]
        return out

    def pending(self, kind: type | None = None) -> bool:
        with self._lock:
            return bool(self._pending) if kind is None else kind in self._pending
