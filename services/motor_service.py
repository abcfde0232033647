"""Motor control service: owns the drives and runs services/motor_controller.py over Zenoh.

Zenoh callbacks only validate messages and queue them (encoder samples go to a latest-value
slot, so 200 Hz of them never crowd a command out); one control thread owns the Modbus bus,
feeds the controller, and executes the writes it returns in order. A failed write goes back
to the controller as a `BusFailure`, which faults it (quick stop on every drive).
"""

from __future__ import annotations

import collections
import contextlib
import math
import queue
import threading
import time
from collections.abc import Callable

import numpy as np
import zenoh

from drivers.modbus_link import MotorError, MotorFault
from drivers.motors import JointFrame, MotorBus
from drivers.sc040b import STATUS_TARGET_REACHED
from planner.aspect import load_or_build
from planner.certify import Certifier
from planner.validity import ValidityChecker
from schemas.messages import (
    MSGPACK,
    EncodersMeasuredJs,
    ErrorInfo,
    Estop,
    MotorsMeasuredJs,
    MotorsSetpointJs,
    MoveJp,
    OperatingState,
    SchemaError,
    ServoJf,
    StateCommand,
    decode,
    encode,
    mime_of,
)
from services.config import StackConfig, load_device_and_geometry
from services.execution_tube import device_tube
from services.keys import Keys
from services.log import EventLog
from services.motor_controller import (
    BusFailure,
    MotorController,
    QuickStopReport,
    Refused,
    State,
    TubeStop,
    WatchdogStop,
    Write,
)
from services.runtime import device_port, drain, serve_node, service_main
from services.trajectory import Motion, compile_prediction
from services.warmup import compiling

COMMAND_WINDOW_S = 0.005  # per cycle, commands are taken for this long before the tick
BUS_WAIT_S = 60.0  # at start, how long the drives' bus may take to appear
REFUSALS_LOGGED = 100  # the first refusals are logged one by one, then every 100th
BUS_RETRY_S = 0.5
WATCHDOG_POLL_S = 0.02  # the watchdog's sleep while the drives are not enabled
ENCODER_GAP_LOG_S = 0.06  # a reading that comes this long after the previous one is logged (the feed is 200 Hz)


class ReadingClock:
    """When each encoder reading was taken, on this host's clock, from the board's own
    sequence numbers: the board samples on its timer at `period`, so a reading n periods after
    another was taken n periods later, however late it arrives. Arrival minus n periods, at
    its smallest over the last `window_s`, is the least-delayed reading's offset; each
    reading is stamped at that offset plus its own n periods, never later than its arrival.
    A reading delivered late after a stall (frames in a burst) is then compared with the
    predicted curve at the instant it was taken, not when it came. A restart of the board or
    of the encoder service (the sequence going back, or jumping more than `reset_after_s`)
    starts the estimate again from that reading's arrival."""

    def __init__(self, period: float, window_s: float = 2.0, reset_after_s: float = 1.0) -> None:
        self.period, self.window_s, self.reset_after_s = period, window_s, reset_after_s
        self.last_seq: int | None = None
        self.n = 0
        # (arrival, offset) of the window's readings, offsets increasing: its front is the minimum
        self.offsets: collections.deque[tuple[float, float]] = collections.deque()

    def stamp(self, seq: int, arrived: float) -> float:
        step = None if self.last_seq is None else seq - self.last_seq
        if step is None or step <= 0 or step * self.period > self.reset_after_s:
            self.n, self.offsets = 0, collections.deque()
        else:
            self.n += step
        self.last_seq = seq
        offset = arrived - self.n * self.period
        while self.offsets and self.offsets[-1][1] >= offset:  # a sliding minimum: a smaller offset wins from now on
            self.offsets.pop()
        self.offsets.append((arrived, offset))
        while self.offsets[0][0] < arrived - self.window_s:
            self.offsets.popleft()
        return min(arrived, self.offsets[0][1] + self.n * self.period)


def execute(bus: MotorBus, writes: list[Write], went_out: list[float] | None = None) -> list:
    """Carry the controller's writes out in order; the first failure stops the rest and is
    returned as an event for the controller (with a quick-stop report, if drives were silent).
    With `went_out`, each target's instant (monotonic, the middle of its exchange) goes there."""
    for w in writes:
        try:
            if w.op == "quick_stop_all":
                failures = bus.quick_stop_all()
                if failures:
                    return [QuickStopReport(len(failures))]
            elif w.op == "release_stop":  # a hand-back's torque mode after its own quick stop, no later one
                bus.release(*w.args)
            elif w.op == "ramp":
                speed, accel = w.args
                s = bus.slave(w.joint)
                bus.write(s, "ramp_speed_max", speed)
                bus.write_run(s, {"ramp_accel_max": accel, "ramp_decel_max": accel})  # 353-354: one frame
            elif w.op == "move_to" and went_out is not None:
                before = time.monotonic()
                bus.move_to(w.joint, *w.args)
                went_out.append((before + time.monotonic()) / 2)
            else:
                getattr(bus, w.op)(w.joint, *w.args)
        except MotorError as exc:
            refused_torque = w.op == "set_torque" and not isinstance(exc, MotorFault)
            return [BusFailure(exc.code, str(exc), fatal=not refused_torque)]
    return []


class MotorNode:
    """The motor service's I/O around one MotorController: subscriptions in, bus writes and
    state messages out. One control thread calls `cycle`; callbacks only queue."""

    def __init__(
        self,
        cfg: StackConfig,
        session: zenoh.Session,
        bus: MotorBus,
        ctl: MotorController,
        log: EventLog,
        gear_ratio: float,
        home: np.ndarray,
        encoder_hz: float = 200.0,
    ) -> None:
        self.cfg, self.session, self.bus, self.ctl, self.log = cfg, session, bus, ctl, log
        self.gear_ratio, self.home = gear_ratio, home
        self.keys = Keys(cfg.dev)
        self.inbox: queue.Queue = queue.Queue(maxsize=256)
        self.estop: Estop | None = None  # an e-stop waiting for the control thread (never queued)
        self.estop_received: float | None = None  # when the latest e-stop reached this process (wall clock)
        self.refused: Refused | None = None  # the latest refused message, for the state's last_error
        self.refusals = 0
        self.dropped = 0
        self.estop_now = threading.Event()
        self.wake = threading.Event()  # the e-stop thread's: an e-stop, or a new reading to hold to its tube
        self.tube_stop: TubeStop | None = None  # set by the e-stop thread's tube check, taken by the control thread
        self._tube_lock = threading.Lock()  # held by a tube stop from its quick stop until tube_stop is set
        self.stale_stop: WatchdogStop | None = None  # set by the watchdog, taken by the control thread
        self.internal_errors: list[float] = []  # when control cycles raised, the last second's
        self._closing = threading.Event()
        self._estop_worker = threading.Thread(target=self._estop_thread, daemon=True, name="estop")
        self._estop_worker.start()
        self.pub_state = session.declare_publisher(self.keys.operating_state, encoding=MSGPACK)
        self.pub_js = session.declare_publisher(self.keys.motors_js, encoding=MSGPACK)
        self.pub_setpoint = session.declare_publisher(self.keys.motors_setpoint, encoding=MSGPACK)
        k = self.keys
        self._encoder_at = math.inf  # when the last reading came (inf: none yet, so no gap is logged)
        self.reading_clock = ReadingClock(1.0 / encoder_hz)
        self.subs = [
            session.declare_subscriber(k.encoders_js, self.on_encoders),
            session.declare_subscriber(k.state_command, self.command_handler(StateCommand)),
            session.declare_subscriber(k.move_jp, self.command_handler(MoveJp)),
            session.declare_subscriber(k.servo_jf, self.command_handler(ServoJf)),
            session.declare_subscriber(k.estop, self.command_handler(Estop)),
            session.liveliness().declare_subscriber(k.alive("orchestrator"), self.on_orchestrator),
        ]
        self.period = 1.0 / cfg.state_hz
        self.next_pub = 0.0
        self._running = None  # the move running at the end of the last cycle
        self._set_times: list[float] = []  # the running stream's sets, how long each took on the bus

    # ----- callbacks (Zenoh threads) --------------------------------------------------------
    def on_orchestrator(self, sample: zenoh.Sample) -> None:
        """The orchestrator left (crash, restart, cut off). A move in progress was certified
        whole, so it runs to its end; the drives then hold Q (ENABLED) until told otherwise.
        Said in the log and in the state's notice, for whoever follows the device."""
        if sample.kind != zenoh.SampleKind.DELETE:
            return
        mv = self.ctl.move
        if mv is not None:
            self.ctl.notice = f"orchestrator lost during move {mv.move_id}: finishing the certified move, then holding"
        self.log(
            "orchestrator_lost",
            move_id=None if mv is None else mv.move_id,
            action="finishing the certified move" if mv is not None else "holding",
        )

    def on_encoders(self, sample: zenoh.Sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), EncodersMeasuredJs, mime_of(sample.encoding))
        except SchemaError:
            return
        now = time.monotonic()
        self.ctl.on_encoders(np.asarray(msg.q), self.reading_clock.stamp(msg.seq, now))
        self.wake.set()  # the e-stop thread holds the reading to the move's tube at once
        gap, self._encoder_at = now - self._encoder_at, now
        if gap > ENCODER_GAP_LOG_S:
            # Where a late reading was held up: by the encoder service (its stamp was late too)
            # or on the way here (stamp -> this callback; the stamp is the same host's
            # monotonic clock). Rare by definition: a log line from the callback is fine.
            self.log(
                "encoder_gap",
                gap_ms=round(gap * 1e3, 1),
                transit_ms=round((now - msg.stamp) * 1e3, 1),
                seq=msg.seq,
                state=self.ctl.state.value,
            )

    def command_handler(self, kind):
        """A Zenoh callback that never blocks (a blocked callback thread stops the session's
        keep-alives, and a flood would then cost the service its lease). An e-stop wakes the
        e-stop thread, which stops the drives at once, and reaches the controller as a flag,
        never queued behind anything; a
        refused message is kept as the latest refusal (a flood of junk takes no queue room);
        valid commands are queued, and one that finds the queue full is dropped and said."""

        def on_sample(sample: zenoh.Sample) -> None:
            if kind is Estop:
                self.estop_received = time.time()
                self.estop_now.set()  # the e-stop thread writes the quick stop (this thread never waits on the bus)
                self.wake.set()
            try:
                msg = decode(sample.payload.to_bytes(), kind, mime_of(sample.encoding))
            except SchemaError as exc:
                self.refusals += 1
                if self.refusals <= REFUSALS_LOGGED or self.refusals % REFUSALS_LOGGED == 0:
                    self.log(
                        "refused",
                        key=str(sample.key_expr),
                        code=exc.code,
                        message=exc.message[:200],
                        refused_total=self.refusals,
                    )
                # An e-stop stops, whatever its payload; anything else is only remembered.
                if kind is not Estop:
                    self.refused = Refused(exc.code, exc.message)
                    return
                msg = Estop(reason=f"malformed e-stop honoured ({exc.message[:200]})")
            if isinstance(msg, Estop):
                self.estop = msg
                return
            try:
                self.inbox.put_nowait(msg)
            except queue.Full:  # said in the state message and the log (an atomic assignment)
                self.dropped += 1
                self.ctl.last_error = ErrorInfo("BUSY", f"command queue full: {kind.__name__} dropped")
                self.log("dropped", key=str(sample.key_expr), dropped_total=self.dropped)

        return on_sample

    def _estop_thread(self) -> None:
        """Waits for e-stops and writes their quick stop at once, between two exchanges of
        the control loop on the bus (MotorBus serialises exchanges). It is also the encoder
        watchdog: while the drives are enabled it wakes when the latest reading goes stale,
        not at the control cycle's next tick (which a bus exchange or a command may delay)."""
        while not self._closing.is_set():
            woke = self.wake.wait(self._watchdog_wait())
            if woke:
                self.wake.clear()
            if self.estop_now.is_set():
                self.estop_now.clear()
                self._guarded(self.quick_stop_now)
            elif self.ctl.state == State.ENABLED and self.ctl.stale_in() <= 0:
                self._guarded(self.watchdog_stop)
            elif woke and self.tube_stop is None and (why := self.ctl.tube_exceeded()) is not None:
                self._guarded(lambda why=why: self.tube_exceeded_stop(why))

    def _watchdog_wait(self) -> float:
        """How long the e-stop thread may sleep: until the reading goes stale while the drives
        are enabled (plus a millisecond, so it wakes after, not before; a reading meanwhile
        only moves that later), else a short poll that notices an enable soon enough."""
        if self.ctl.state != State.ENABLED:
            return WATCHDOG_POLL_S
        return max(self.ctl.stale_in() + 0.001, 0.001)

    def _guarded(self, stop) -> None:
        try:
            stop()
        except Exception as exc:  # the control thread's fault handling still follows
            self.log("quick_stop_failed", error=f"{type(exc).__name__}: {exc}")

    def quick_stop_now(self) -> None:
        """An e-stop's quick stop, written at once (not after the queued commands and the
        control cycle's reads); the controller then takes the e-stop first and faults. A
        repeated e-stop soon after a confirmed quick stop costs no bus time (MotorBus skips
        it while latched) and is not logged again: a flood of e-stops must not keep this
        thread on the bus or flood the log."""
        self._quick_stop("ESTOP", path="e-stop callback", received_ts=self.estop_received)

    def watchdog_stop(self) -> None:
        """The encoder feed went stale with the drives enabled: quick stop now, and the
        controller faults at its next cycle (even if a reading arrives meanwhile)."""
        age_ms = round((self.ctl.watchdog_s - self.ctl.stale_in()) * 1e3, 1)
        self.stale_stop = WatchdogStop(f"encoder data stale ({age_ms} ms old): motors stopped")
        self._quick_stop("STALE_STATE", path="watchdog", reading_age_ms=age_ms)

    def tube_exceeded_stop(self, why: str, code: str = "TUBE_EXCEEDED") -> None:
        """The latest reading left the running move's tube (or, from the control cycle, a drive
        sat at its torque limit): quick stop now (not at the control cycle's next tick, which a
        bus exchange may delay); the controller hands the device back or faults at its next cycle."""
        with self._tube_lock:  # the stop and its verdict together (apply() waits here for both)
            self._quick_stop(code, path="tube monitor", why=why)
            self.tube_stop = TubeStop(why, self.bus.stops, "INTERFERENCE" if self.ctl.hand_back else code)

    def _quick_stop(self, cause: str, **said) -> None:
        """The e-stop thread's quick stop on every drive, and its log line; none while the
        drives are still stopped by a confirmed one (MotorBus.still_stopped)."""
        if self.bus.still_stopped():
            return
        failures = self.bus.quick_stop_all()
        self.log("quick_stop", cause=cause, silent_drives=len(failures), **said, **self.bus.last_quick_stop)

    # ----- the control thread ----------------------------------------------------------------
    def apply(self, writes: list[Write], went_out: list[float] | None = None) -> None:
        """Execute, feeding failures back; bounded: a fault's quick stop ends the chain."""
        for _ in range(3):
            events = execute(self.bus, writes, went_out)
            if any(w.op == "quick_stop_all" for w in writes):  # its time stamp is when every drive was told
                self.log(
                    "quick_stop",
                    cause=None if self.ctl.last_error is None else self.ctl.last_error.code,
                    path="control cycle",
                    silent_drives=sum(getattr(ev, "silent_drives", 0) for ev in events),
                    **self.bus.last_quick_stop,
                )
            if not events:
                return
            if any(getattr(ev, "code", None) == "STOP_LATCHED" for ev in events):
                # a quick stop latched while these writes went out; the e-stop thread's verdict on
                # it goes first: the tube monitor's (the lock waits for it to be said), a hand-back
                # which that refusal then does not fault; an e-stop's; the watchdog's (stale data)
                with self._tube_lock:
                    left, self.tube_stop = self.tube_stop, None
                if left is not None:
                    events = [left, *events]
                elif self.estop is not None:  # an e-stop's own quick stop: the e-stop is the verdict
                    self.take_estop()
                elif self.stale_stop is not None:
                    stale, self.stale_stop = self.stale_stop, None
                    events = [stale, *events]
            state = self.ctl.state
            writes = [w for ev in events for w in self.ctl.handle(ev)]
            if self.ctl.state != state:
                self.log("fault", code=self.ctl.last_error.code, message=self.ctl.last_error.message)

    def step(self, msg) -> None:
        ctl = self.ctl
        before = (ctl.state, ctl.control)
        if (
            isinstance(msg, StateCommand)
            and msg.command == "enable"
            and self.estop is None
            and not self.estop_now.is_set()
        ):
            self.bus.clear_stops()  # an explicit enable, with no e-stop pending, lifts the stop latch
        self.apply(ctl.handle(msg))
        err = None if ctl.last_error is None else ctl.last_error.code
        if isinstance(msg, Estop):
            self.log("estop", reason=msg.reason, state=ctl.state.value, error=err)
        elif (ctl.state, ctl.control) != before:
            self.log("state", state=ctl.state.value, control=ctl.control, cause=type(msg).__name__, error=err)
        elif isinstance(msg, MoveJp):
            ok = ctl.move is not None and ctl.move.move_id == msg.move_id
            self.log("move_accepted" if ok else "move_refused", move_id=msg.move_id, error=None if ok else err)

    def take_estop(self, taken: int = 0) -> bool:
        """A pending e-stop, handled before anything queued (what was queued before it is
        void). Checked before every queued command, so a stream of commands cannot keep the
        controller from an e-stop the e-stop thread has already written."""
        estop, self.estop = self.estop, None
        if estop is None:
            return False
        if void := taken + len(drain(self.inbox)):
            self.log("superseded", by="estop", commands=void)
        self.step(estop)
        return True

    def cycle(self) -> None:
        """One control period: queued commands, the drives' status if asked, a tick, publish."""
        ctl, bus = self.ctl, self.bus
        self.take_estop()
        stale, self.stale_stop = self.stale_stop, None
        if stale is not None:
            self.step(stale)
        left, self.tube_stop = self.tube_stop, None
        if left is not None:
            self.step(left)
        refused, self.refused = self.refused, None
        if refused is not None:
            self.step(refused)
        deadline = time.monotonic() + COMMAND_WINDOW_S
        while True:
            try:
                msg = self.inbox.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                break
            if self.take_estop(taken=1):  # arrived meanwhile: it goes first, and voids this command too
                continue
            self.step(msg)
        reached = None
        if ctl.wants_drive_status():
            try:
                reached = all(bus.read(bus.slave(j), "status") & STATUS_TARGET_REACHED for j in range(3))
            except MotorError as exc:
                self.apply(ctl.handle(BusFailure(exc.code, str(exc))))
        state = ctl.state
        writes = ctl.tick(reached)
        streaming = ctl.move is not None and ctl.move.execution.streamed
        sent = any(w.op == "move_to" for w in writes)
        t_set, went_out = time.perf_counter(), []
        self.apply(writes, went_out)
        if sent:
            ctl.targets_out(went_out)  # the move's clock from when its targets reached the drives
        if streaming and sent:
            self._set_times.append(time.perf_counter() - t_set)  # how long a set of targets took to go out
        if self._running is not None and ctl.move is not self._running:  # ended in this cycle, however
            self._move_ended(self._running)
        self._running = ctl.move
        if ctl.trip is not None:  # the monitor's verdict in the cycle: the same stop as the e-stop thread's
            why, ctl.trip = ctl.trip, None
            if self.tube_stop is None:  # (unless that thread has just made it)
                self._guarded(lambda: self.tube_exceeded_stop(why, "INTERFERENCE"))
        if ctl.state != state:
            self.log("state", state=ctl.state.value, control=ctl.control, cause="tick", error=ctl.last_error.code)
        now = time.monotonic()
        # While a stream runs the readings follow a set of targets, so they never delay the next one.
        streaming = ctl.move is not None and ctl.move.execution.streamed
        if now >= self.next_pub and (not streaming or sent or now - self.next_pub > self.period):
            # On a fixed grid (a late cycle does not push every later one back); after a stall
            # of more than a period, a new grid from now.
            self.next_pub = self.next_pub + self.period if now - self.next_pub < self.period else now + self.period
            self.pub_state.put(encode(ctl.snapshot()))
            try:
                measured = _measured_js(bus, self.gear_ratio, self.home, now)
                ctl.on_drive_torques([e * 1000.0 for e in measured.effort], ctl.clock())
                self.pub_js.put(encode(measured))
                if (setpoint := ctl.setpoint(now)) is not None:  # (now: the controller's clock too)
                    move_id, q = setpoint
                    self.pub_setpoint.put(encode(MotorsSetpointJs(stamp=now, move_id=move_id, position=q.tolist())))
            except MotorError as exc:
                self.apply(ctl.handle(BusFailure(exc.code, str(exc))))

    def _move_ended(self, mv) -> None:
        """A move is over (done, stopped or handed back): said in the log, with how its
        stream went (`smooth`)."""
        said = {
            "move_id": mv.move_id,
            "strategy": mv.strategy,
            "tube_deviation_deg": round(math.degrees(mv.tube), 4),
            "targets_after_ms_max": round(mv.targets_after * 1e3, 2),
            "target_skew_ms_max": round(mv.target_skew * 1e3, 2),
        }
        if mv.execution.streamed:
            said |= {
                "stream_late_ms_max": round(mv.stream_late * 1e3, 2),
                "stream_sets_skipped": mv.stream_skipped,
                "stream_offset_ms_max": round(float(np.max(np.abs(mv.stream_offsets))) * 1e3, 2),
                "stream_offset_residual_ms_max": round(mv.offset_residual * 1e3, 2),
            }
            if sets := self._set_times:
                said |= {
                    "set_ms_p50": round(float(np.percentile(sets, 50)) * 1e3, 2),
                    "set_ms_p99": round(float(np.percentile(sets, 99)) * 1e3, 2),
                    "set_ms_max": round(max(sets) * 1e3, 2),
                }
        self._set_times = []
        self.log("move_ended", **said, error=None if self.ctl.last_error is None else self.ctl.last_error.code)

    def run(self, stop: threading.Event, announce: Callable[[], None]) -> None:
        self.apply([w for j in range(3) for w in (Write("configure", j), Write("disable", j))])
        announce()  # subscribed, and the drives configured and disabled
        while not stop.is_set():
            try:
                self.cycle()
            except Exception as exc:  # a bug, or a bus failure the cycle did not handle:
                self.internal_error(exc)  # never leave the drives on their last command

    def internal_error(self, exc: Exception) -> None:
        """A control cycle raised: said in the log, and the controller faults as on a bus
        failure (quick stop on every drive). Many in a row end the service (its supervisor
        sees it go, and so does every client, by its liveliness token)."""
        import traceback

        now = time.monotonic()
        self.internal_errors = [t for t in self.internal_errors if now - t < 1.0] + [now]
        where = traceback.extract_tb(exc.__traceback__)[-1] if exc.__traceback__ else None
        self.log(
            "internal_error",
            error=f"{type(exc).__name__}: {exc}"[:300],
            at=None if where is None else f"{where.filename.rsplit('/', 1)[-1]}:{where.lineno}",
        )
        if len(self.internal_errors) > 10:
            raise exc
        try:
            self.apply(
                self.ctl.handle(BusFailure("INTERNAL", f"control cycle failed: {type(exc).__name__}: {exc}"[:300]))
            )
        except Exception:  # the bus itself may be what failed: the quick stop is still tried
            with contextlib.suppress(Exception):
                self.bus.quick_stop_all()
        time.sleep(self.period)

    def close(self) -> None:
        """Stop and disable every drive, say DISABLED, release the bus."""
        for s in self.subs:
            s.undeclare()
        self._closing.set()
        self._estop_worker.join(timeout=2)
        try:
            self.bus.quick_stop_all()
            for j in range(3):
                self.bus.disable(j)
        except MotorError:
            pass
        self.pub_state.put(
            encode(OperatingState(stamp=time.monotonic(), state="DISABLED", is_busy=False, control="off"))
        )
        self.bus.close()


def _connect(bus: MotorBus, log: EventLog, wait_s: float = BUS_WAIT_S) -> MotorBus:
    """Open the bus, retrying for a while: in a container deployment the drives' bridge (or
    the simulated device) may start after this service."""
    deadline = time.monotonic() + wait_s
    for attempt in range(int(wait_s / BUS_RETRY_S) + 1):
        try:
            bus.connect()
            if attempt:
                log("bus_connected", port=bus.port, after_attempts=attempt + 1)
            return bus
        except MotorError as exc:
            if time.monotonic() > deadline:
                raise
            if attempt == 0:
                log("bus_unavailable", port=bus.port, error=str(exc), retry_s=BUS_RETRY_S, wait_s=wait_s)
            time.sleep(BUS_RETRY_S)
    raise MotorError("NO_BUS", f"no Modbus bus at {bus.port} after {wait_s} s")


def serve(cfg: StackConfig, log: EventLog):
    loaded = load_device_and_geometry(cfg)
    device, geometry = loaded.device, loaded.geometry
    checker = ValidityChecker(geometry)
    home = geometry.q_home
    with compiling(log, "motor"):
        log("loading", what="aspect A3 grid")
        aspect, _ = load_or_build(checker)
        certifier = Certifier(checker, aspect)
        # Load the compiled kernels now: the liveliness token (declared after this) means ready,
        # and the first move_jp must not wait for its certification.
        log("loading", what="certifier and curve prediction kernels")
        certifier.compile(home + np.radians([2.0, -2.0, 2.0]), home, tube=True)
        compile_prediction()  # and the curve prediction every move_jp runs on the control thread
    log("waiting_for_bus", port=cfg.modbus_port or None, ports_file=None if cfg.modbus_port else cfg.ports_file)
    frame = JointFrame.of(geometry.q_home, geometry.joint_lower, geometry.joint_upper)
    # The bus before the token: a motor service that cannot reach its drives is not ready.
    bus = _connect(MotorBus(device_port(cfg, "modbus"), device.motors, frame), log)

    def make(session: zenoh.Session) -> MotorNode:
        ctl = MotorController(
            bus.limits,
            certifier.certify,
            cfg.watchdog_s,
            time.monotonic,
            device.motors.gear_ratio,
            device_tube(device),
            motion=Motion.of(device),
            hand_back=device.execution.hand_back,
            torque_limit_hold_s=device.execution.torque_limit_hold_s,
        )
        return MotorNode(
            cfg, session, bus, ctl, log, device.motors.gear_ratio, geometry.q_home, device.encoders.rate_hz
        )

    return serve_node(make)


def _measured_js(bus: MotorBus, gear_ratio: float, home: np.ndarray, now: float) -> MotorsMeasuredJs:
    st = [bus.motion(j) for j in range(3)]  # one exchange per drive: the control cycle stays short
    return MotorsMeasuredJs(
        stamp=now,
        position=[(s["position"] - home[j]) * gear_ratio for j, s in enumerate(st)],
        velocity=[s["velocity"] * gear_ratio for s in st],
        effort=[s["torque_mNm"] / 1000.0 for s in st],
    )


def main(argv: list[str] | None = None) -> int:
    return service_main("motor", __doc__.splitlines()[0], lambda cfg, _args, log: serve(cfg, log), argv)


if __name__ == "__main__":
    raise SystemExit(main())
