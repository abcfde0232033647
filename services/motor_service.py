"""Motor control service: owns the drives and runs services/motor_controller.py over Zenoh.

Zenoh callbacks only validate messages and queue them (encoder samples go to a latest-value
slot, so 200 Hz of them never crowd a command out; an e-stop's verdict to the stop arbiter);
one control thread owns the Modbus bus and the controller, and executes the writes it
returns in order; the stop thread (services/motor_stops.py) writes the quick stops that
cannot wait for a control cycle. A failed write goes back
to the controller as a `BusFailure`, which faults it (quick stop on every drive).
"""

from __future__ import annotations

import contextlib
import math
import queue
import threading
import time
from collections.abc import Callable

import numpy as np
import zenoh

from drivers.bus_ops import BusFailure, BusOp, Write
from drivers.modbus_link import MotorError
from drivers.motors import JointFrame, MotorBus
from drivers.sc040b import STATUS_TARGET_REACHED
from motion.budget import radius_budget
from motion.compile import Drives
from motion.model import Motion
from motion.prediction import compile_prediction
from planner.aspect import load_or_build
from planner.certify import Certifier
from planner.validity import ValidityChecker
from schemas.messages import (
    MSGPACK,
    EncodersMeasuredJs,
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
from services.feed_timing import FeedLog
from services.keys import Keys
from services.log import EventLog
from services.motor_controller import MotorController
from services.motor_events import MoveCompiled, OrchestratorLost, Refused
from services.motor_stops import StopThread
from services.move_compiler import MoveCompiler
from services.reading_clock import ReadingClock
from services.runtime import device_port, drain, serve_node, service_main
from services.stop_arbiter import StopArbiter
from services.warmup import compiling

COMMAND_WINDOW_S = 0.005  # per cycle, commands are taken for this long before the tick
BUS_WAIT_S = 60.0  # at start, how long the drives' bus may take to appear (a container's bridge starting after)
REFUSALS_LOGGED = 100  # the first refusals are logged one by one, then every 100th


class MotorNode:
    """The motor service's I/O around one MotorController: subscriptions in, bus writes and
    state messages out. One control thread calls `cycle` and alone changes the controller;
    callbacks only queue (commands), fill a slot (the latest reading, the latest refusal) or
    put a stop's verdict into the arbiter (an e-stop)."""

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
        self.refused: Refused | None = None  # the latest refused or dropped message, for the state's last_error
        self.orchestrator_lost = False  # said in the state's notice by the control thread
        self.refusals = 0
        self.dropped = 0
        self.arbiter = StopArbiter()
        self.stops = StopThread(bus, ctl, self.arbiter, log)
        self.stops.start()
        self.compiler = MoveCompiler(ctl.drives, ctl.certify, log)
        self.internal_errors: list[float] = []  # when control cycles raised, the last second's
        self.pub_state = session.declare_publisher(self.keys.operating_state, encoding=MSGPACK)
        self.pub_js = session.declare_publisher(self.keys.motors_js, encoding=MSGPACK)
        self.pub_setpoint = session.declare_publisher(self.keys.motors_setpoint, encoding=MSGPACK)
        k = self.keys
        self.feed_log = FeedLog(log, time.monotonic)  # the readings' inter-arrival times, as a distribution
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
        self.orchestrator_lost = True
        mv = self.ctl.move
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
        self.ctl.feed.put(np.asarray(msg.q), self.reading_clock.stamp(msg.seq, now))
        self.stops.wake.set()  # the stop thread holds the reading to the move's tube at once
        self.feed_log.arrived(now, msg.stamp, msg.seq, self.ctl.state.value)

    def command_handler(self, kind):
        """A Zenoh callback that never blocks (a blocked callback thread stops the session's
        keep-alives, and a flood would then cost the service its lease). An e-stop's verdict
        goes into the arbiter and wakes the stop thread, which stops the drives at once; a
        refused message is kept as the latest refusal (a flood of junk takes no queue room);
        valid commands are queued, and one that finds the queue full is dropped and said."""

        def on_sample(sample: zenoh.Sample) -> None:
            received = time.time()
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
                self.arbiter.put(msg)  # the verdict first: the quick stop's latch then always finds it
                self.stops.estop(received)
                return
            try:
                self.inbox.put_nowait(msg)
            except queue.Full:  # said in the state message and the log
                self.dropped += 1
                self.refused = Refused("BUSY", f"command queue full: {kind.__name__} dropped")
                self.log("dropped", key=str(sample.key_expr), dropped_total=self.dropped)

        return on_sample

    # ----- the control thread ----------------------------------------------------------------
    def apply(self, writes: list[Write], went_out: list[float] | None = None) -> None:
        """Execute, feeding failures back; bounded: a fault's quick stop ends the chain."""
        for _ in range(3):
            events = self.bus.execute(writes, went_out)
            if any(w.op == BusOp.QUICK_STOP_ALL for w in writes):  # its time stamp is when every drive was told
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
                # a quick stop latched while these writes went out: its verdict is in the
                # arbiter (put with the quick stop, under its lock) and is the cause
                self.take_stops()
            state = self.ctl.state
            writes = [w for ev in events for w in self.ctl.handle(ev)]
            if self.ctl.state != state:
                self.log("fault", code=self.ctl.last_error.code, message=self.ctl.last_error.message)

    def step(self, msg) -> None:
        ctl = self.ctl
        before = (ctl.state, ctl.control)
        estop_pending = self.arbiter.pending(Estop) or self.stops.estop_now.is_set()  # (or taken, not yet written)
        if isinstance(msg, StateCommand) and msg.command == "enable" and not estop_pending:
            self.bus.clear_stops()  # an explicit enable, with no e-stop pending, lifts the stop latch
        compiling = ctl.compiling
        self.apply(ctl.handle(msg))
        if (job := ctl.take_compile()) is not None:
            self.compiler.submit(job)  # off this thread; its outcome comes back as MoveCompiled
        err = None if ctl.last_error is None else ctl.last_error.code
        if isinstance(msg, Estop):
            self.log("estop", reason=msg.reason, state=ctl.state.value, error=err)
        elif (ctl.state, ctl.control) != before:
            self.log("state", state=ctl.state.value, control=ctl.control, cause=type(msg).__name__, error=err)
        elif isinstance(msg, MoveJp) and job is None:
            self.log("move_refused", move_id=msg.move_id, error=err)
        elif isinstance(msg, MoveCompiled) and msg.move_id == compiling:
            ok = ctl.move is not None and ctl.move.move_id == msg.move_id
            self.log(
                "move_accepted" if ok else "move_refused",
                move_id=msg.move_id,
                error=None if ok else err,
                compile_ms=round(msg.seconds * 1e3, 2),
            )
        if compiling is not None and ctl.compiling is None and not isinstance(msg, MoveCompiled):
            self.log("move_voided", move_id=compiling, by=type(msg).__name__)  # its outcome will be dropped

    def take_stops(self, taken: int = 0) -> bool:
        """Every pending stop, in the arbiter's order, before anything queued; an e-stop voids
        what was queued before it (`taken`: commands already taken off the queue)."""
        stops = self.arbiter.take()
        if any(isinstance(stop, Estop) for stop in stops) and (void := taken + len(drain(self.inbox))):
            self.log("superseded", by="estop", commands=void)
        for stop in stops:
            self.step(stop)
        return bool(stops)

    def cycle(self) -> None:
        """One control period: pending stops, queued commands, the drives' status if asked, a
        tick, publish."""
        ctl, bus = self.ctl, self.bus
        self.take_stops()
        refused, self.refused = self.refused, None
        if refused is not None:
            self.step(refused)
        if self.orchestrator_lost:
            self.orchestrator_lost = False
            self.step(OrchestratorLost())
        if (compiled := self.compiler.take()) is not None:
            self.step(compiled)
        deadline = time.monotonic() + COMMAND_WINDOW_S
        while True:
            try:
                msg = self.inbox.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                break
            if self.arbiter.pending(Estop) and self.take_stops(taken=1):  # it goes first, and voids this one too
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
        sent = any(w.op == BusOp.MOVE_TO for w in writes)
        t_set, went_out = time.perf_counter(), []
        self.apply(writes, went_out)
        if sent:
            ctl.targets_out(went_out)  # the move's clock from when its targets reached the drives
        if streaming and sent:
            self._set_times.append(time.perf_counter() - t_set)  # how long a set of targets took to go out
        if self._running is not None and ctl.move is not self._running:  # ended in this cycle, however
            self._move_ended(self._running)
        self._running = ctl.move
        if (trip := ctl.take_trip()) is not None:  # the monitor's verdict in the cycle: the stop thread's stop
            self.stops.guarded(lambda: self.stops.monitor_stop(trip.message, "INTERFERENCE", trip.deviation))
        if ctl.state != state:
            self.log("state", state=ctl.state.value, control=ctl.control, cause="tick", error=ctl.last_error.code)
        self._publish(sent)
        self.feed_log.tick()

    def _publish(self, sent: bool) -> None:
        """The operating state and the joint state at state_hz, on a fixed grid; while a stream
        runs, right after a set of targets went out (the readings never delay the next set)."""
        ctl, bus = self.ctl, self.bus
        now = time.monotonic()
        streaming = ctl.move is not None and ctl.move.execution.streamed
        if now < self.next_pub or (streaming and not sent and now - self.next_pub <= self.period):
            return
        # On a fixed grid (a late cycle does not push every later one back); after a stall of
        # more than a period, a new grid from now.
        self.next_pub = self.next_pub + self.period if now - self.next_pub < self.period else now + self.period
        self.pub_state.put(encode(ctl.snapshot()))
        try:
            drives = [bus.motion(j) for j in range(3)]  # one exchange per drive: the control cycle stays short
            ctl.on_drive_torques([d["torque_mNm"] for d in drives], ctl.clock())
            self.pub_js.put(encode(_measured_js(drives, self.gear_ratio, self.home, now)))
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
            "tube_deviation_deg": round(math.degrees(mv.monitor.deviation_max), 4),
            **mv.runner.summary(),
        }
        if mv.execution.streamed and (sets := self._set_times):
            said |= {
                "set_ms_p50": round(float(np.percentile(sets, 50)) * 1e3, 2),
                "set_ms_p99": round(float(np.percentile(sets, 99)) * 1e3, 2),
                "set_ms_max": round(max(sets) * 1e3, 2),
            }
        self._set_times = []
        self.log("move_ended", **said, error=None if self.ctl.last_error is None else self.ctl.last_error.code)

    def run(self, stop: threading.Event, announce: Callable[[], None]) -> None:
        self.ctl.own()
        self.apply([w for j in range(3) for w in (Write("configure", j), Write("disable", j))])
        announce()  # subscribed, and the drives configured and disabled
        self.feed_log.timing.restart()  # the feed as served from now on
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
        self.feed_log.summary()
        self.stops.close()
        self.compiler.close()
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


def serve(cfg: StackConfig, log: EventLog):
    loaded = load_device_and_geometry(cfg)
    device, geometry = loaded.device, loaded.geometry
    checker = ValidityChecker(geometry)
    home = geometry.q_home
    motion = Motion.of(device)
    with compiling(log, "motor"):
        log("loading", what="aspect A3 grid")
        aspect, _ = load_or_build(checker)
        certifier = Certifier(checker, aspect)
        # Load the compiled kernels now: the liveliness token (declared after this) means ready,
        # and the first move_jp must not wait for its certification.
        log("loading", what="certifier and curve prediction kernels")
        certifier.compile(home + np.radians([2.0, -2.0, 2.0]), home, tube=True)
        compile_prediction(motion)  # and the curve prediction every move_jp runs (services/move_compiler.py)
    log("waiting_for_bus", port=cfg.modbus_port or None, ports_file=None if cfg.modbus_port else cfg.ports_file)
    frame = JointFrame.of(geometry.q_home, geometry.joint_lower, geometry.joint_upper)
    # The bus before the token: a motor service that cannot reach its drives is not ready.
    bus = MotorBus(device_port(cfg, "modbus"), device.motors, frame)
    bus.connect_within(BUS_WAIT_S, log)

    def make(session: zenoh.Session) -> MotorNode:
        ctl = MotorController(
            Drives(bus.limits, device.motors.gear_ratio, motion, radius_budget(device)),
            certifier.certify,
            cfg.watchdog_s,
            time.monotonic,
            hand_back=device.execution.hand_back,
            torque_limit_hold_s=device.execution.torque_limit_hold_s,
        )
        return MotorNode(
            cfg, session, bus, ctl, log, device.motors.gear_ratio, geometry.q_home, device.encoders.rate_hz
        )

    return serve_node(make)


def _measured_js(st: list[dict], gear_ratio: float, home: np.ndarray, now: float) -> MotorsMeasuredJs:
    """The drives' motion readings as the joint-side CRTK measured state (effort in N·m)."""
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
