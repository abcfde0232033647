"""The motor service's stop thread: the quick stops that cannot wait for the control cycle.

It wakes for an e-stop, for each new reading and when the latest reading goes stale, and
writes the quick stop at once, between two exchanges of the control loop on the bus
(MotorBus serialises exchanges): an e-stop's (its verdict put by the callback before this
thread is woken), the watchdog's (the feed stale with the drives enabled) and the move
monitor's (a reading outside the running move's tube). Every verdict goes to the
StopArbiter; the control thread takes it from there. This thread only reads the controller."""

from __future__ import annotations

import threading
from collections.abc import Callable

from drivers.motors import MotorBus
from services.log import EventLog
from services.motor_controller import MotorController, State
from services.motor_events import TubeStop, WatchdogStop
from services.stop_arbiter import StopArbiter

WATCHDOG_POLL_S = 0.02  # the thread's sleep while the drives are not enabled


class StopThread:
    def __init__(self, bus: MotorBus, ctl: MotorController, arbiter: StopArbiter, log: EventLog) -> None:
        self.bus, self.ctl, self.arbiter, self.log = bus, ctl, arbiter, log
        self.estop_now = threading.Event()  # an e-stop arrived: its quick stop now
        self.wake = threading.Event()  # an e-stop, or a new reading to hold to its tube
        self.estop_received: float | None = None  # when the latest e-stop reached this process (wall clock)
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="stops")

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self._closing.set()
        self.wake.set()
        self._thread.join(timeout=2)

    def estop(self, received: float) -> None:
        """An e-stop's verdict is in the arbiter: write its quick stop now."""
        self.estop_received = received
        self.estop_now.set()
        self.wake.set()

    def _run(self) -> None:
        while not self._closing.is_set():
            woke = self.wake.wait(self._watchdog_wait())
            if woke:
                self.wake.clear()
            if self.estop_now.is_set():
                self.estop_now.clear()
                self.guarded(self.quick_stop_now)
            elif self.ctl.state == State.ENABLED and self.ctl.stale_in() <= 0:
                self.guarded(self.watchdog_stop)
            elif woke and (trip := self.ctl.tube_check()) is not None:
                self.guarded(lambda trip=trip: self.monitor_stop(trip.message, trip.code, trip.deviation))

    def _watchdog_wait(self) -> float:
        """Until the reading goes stale while the drives are enabled (plus a millisecond, so it
        wakes after, not before; a reading meanwhile only moves that later), else a short
        poll that notices an enable soon enough."""
        if self.ctl.state != State.ENABLED:
            return WATCHDOG_POLL_S
        return max(self.ctl.stale_in() + 0.001, 0.001)

    def guarded(self, stop: Callable[[], None]) -> None:
        """A stop whose bus failure is logged, not raised: the control thread's fault handling follows."""
        try:
            stop()
        except Exception as exc:  # the control thread's fault handling still follows
            self.log("quick_stop_failed", error=f"{type(exc).__name__}: {exc}")

    def quick_stop_now(self) -> None:
        """An e-stop's quick stop, written at once (not after the queued commands and the
        control cycle's reads). A repeated e-stop soon after a confirmed quick stop costs no
        bus time (MotorBus skips it while latched) and is not logged again: a flood of e-stops
        must not keep this thread on the bus or flood the log."""
        self._quick_stop("ESTOP", path="e-stop callback", received_ts=self.estop_received)

    def watchdog_stop(self) -> None:
        """The encoder feed went stale with the drives enabled: quick stop now, and the
        controller faults at its next cycle (even if a reading arrives meanwhile)."""
        age_ms = round((self.ctl.watchdog_s - self.ctl.stale_in()) * 1e3, 1)
        self.arbiter.stop(
            WatchdogStop,
            lambda: self._quick_stop("STALE_STATE", path="watchdog", reading_age_ms=age_ms),
            lambda: WatchdogStop(f"encoder data stale ({age_ms} ms old): motors stopped"),
        )

    def monitor_stop(self, why: str, code: str = "TUBE_EXCEEDED", deviation: float = 0.0) -> None:
        """The latest reading left the running move's tube (or, from the control cycle, a
        drive sat at its torque limit): quick stop now; the controller hands the device back
        or faults when the control thread takes the verdict."""
        self.arbiter.stop(
            TubeStop,
            lambda: self._quick_stop(code, path="tube monitor", why=why),
            lambda: TubeStop(why, self.bus.stops, "INTERFERENCE" if self.ctl.hand_back else code, deviation),
        )

    def _quick_stop(self, cause: str, **said) -> None:
        """The quick stop on every drive, and its log line; none while the drives are still
        stopped by a confirmed one (MotorBus.still_stopped)."""
        if self.bus.still_stopped():
            return
        failures = self.bus.quick_stop_all()
        self.log("quick_stop", cause=cause, silent_drives=len(failures), **said, **self.bus.last_quick_stop)
