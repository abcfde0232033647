"""The motor controller as a state machine: commands and sensor inputs in, drive writes out.

No Zenoh, no bus and no threads in here (ros2_control's lifecycle, CRTK's operating states):
`handle` takes one validated command or event and returns the writes to send; `tick` runs one
control cycle on the latest reading and returns writes too. The motor service executes the
writes on the bus in order and reports a failed write back as a `BusFailure`, which faults
the machine. Only the motor service's control thread calls in (`own`: checked under the
suite); other threads only read (`tube_check`, `stale_in`, `state`).

Safety rules, each a transition below:
- a move_jp runs only once compiled and certified (motion.compile: the curve the drives will
  trace, in its execution tube; off the control thread, services/move_compiler.py, its outcome
  back here as MoveCompiled), must start within 1 degree of the measured state, and starts
  only if the device is still where it was compiled from and nothing voided it meanwhile (a
  stop, a fault, a state command);
- while ENABLED, no encoder sample for `watchdog_s` means quick stop and FAULT;
- an e-stop means quick stop and FAULT; only an explicit `enable` leaves FAULT;
- the bus range-checks every write before it is sent (drivers/motors.py).
A running move is a `motion.runner.MoveRunner` (its targets) and a `motion.monitor.MoveMonitor`
(each reading against the predicted curve, and the drives' torques).

Hand-back (with `hand_back`, the default for a device a person holds): a move whose measured
state leaves the monitor's limit, or in which a drive sits at its torque limit for
`torque_limit_hold_s`, is quick-stopped at once (the stop the tube is certified for) and,
once braked, the drives go to torque mode with zero effort: the hand that pushed moves the
device freely. The state stays ENABLED in torque control with last_error INTERFERENCE, and
the next move starts from wherever the hand left the device. Without it such a move faults
(TUBE_EXCEEDED), leaving the device stiff.
"""

from __future__ import annotations

import enum
import math
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from drivers.bus_ops import BusFailure, BusOp, QuickStopReport, Write
from motion.compile import CertifiedMove, Certify, Drives, MoveRefused
from motion.monitor import MoveMonitor, TorqueRule, Trip
from motion.runner import MoveRunner, RampRegisters
from schemas.messages import ErrorInfo, Estop, MoveJp, OperatingState, ServoJf, StateCommand
from services.motor_events import CompileMove, MoveCompiled, OrchestratorLost, Refused, TubeStop, WatchdogStop
from services.move_compiler import compile_job

FINISHED_KEPT = 16
START_DRIFT = math.radians(0.2)  # how far the device may have moved while its move compiled (about 2 counts)
RELEASE_MARGIN_S = 0.02  # after the quick stop's braking time, before the hand-back's torque mode
CHECK_OWNER = os.environ.get("QSPM_CHECK_OWNER") == "1"  # the suite's: a write from another thread raises


class State(enum.Enum):
    DISABLED = "DISABLED"  # every drive's power stage off
    ENABLED = "ENABLED"  # the drives hold or move, in position or torque control
    PAUSED = "PAUSED"  # quick-stopped by a `stop` command; holding
    FAULT = "FAULT"  # quick-stopped by a safety rule; only `enable` leaves it


Command = (
    StateCommand
    | MoveJp
    | ServoJf
    | Estop
    | BusFailure
    | QuickStopReport
    | Refused
    | WatchdogStop
    | TubeStop
    | OrchestratorLost
    | MoveCompiled
)


class LatestReading:
    """The latest joint reading and when it was taken (the controller's clock): a slot of one,
    written by the sensor's callback in one assignment, read by whoever needs it."""

    def __init__(self) -> None:
        self.value: tuple[np.ndarray | None, float] = (None, -math.inf)

    def put(self, q: np.ndarray, stamp: float) -> None:
        self.value = (q, stamp)


@dataclass(frozen=True)
class HandBack:
    """A hand-back under way: the drives are braking; at `due` they go to torque mode, zero effort."""

    due: float
    stops: int


@dataclass(frozen=True)
class ActiveMove:
    """A running move: what was certified, its targets, its monitor."""

    plan: CertifiedMove
    runner: MoveRunner
    monitor: MoveMonitor

    @property
    def move_id(self) -> str:
        return self.plan.move_id

    @property
    def strategy(self) -> str:
        return self.plan.strategy

    @property
    def execution(self):
        return self.plan.execution


def _all(op: BusOp) -> list[Write]:
    return [Write(op, j) for j in range(3)]


class MotorController:
    """CRTK operating state, control mode, the active move; all transitions in one place."""

    def __init__(
        self,
        drives: Drives,
        certify: Certify,
        watchdog_s: float,
        clock: Callable[[], float],
        hand_back: bool = False,
        torque_limit_hold_s: float = 0.1,
        feed: LatestReading | None = None,
    ) -> None:
        self.drives = drives
        self.hand_back = hand_back  # a move left its tube: hand the device back (INTERFERENCE), not fault
        self.certify = certify  # (waypoints, tube radii or None) -> certificate with .ok and .failure
        self.watchdog_s = watchdog_s
        self.clock = clock
        self.feed = LatestReading() if feed is None else feed
        self.torque_rule = TorqueRule(drives.limits.torque_max_mNm, torque_limit_hold_s)
        self.ramps = RampRegisters()
        self.state = State.DISABLED
        self.control = "off"
        self.last_error: ErrorInfo | None = None
        self.notice: str | None = None  # e.g. the strategy fallback of the current move
        self.move: ActiveMove | None = None
        self.finished: list[str] = []  # moves completed (for the state message)
        self.releasing: HandBack | None = None  # a hand-back waiting for the drives to brake
        self.handed_back: str | None = None  # the move last handed back (the state names it, as a finished one)
        self.handed_back_tube: float | None = None  # and how far it had strayed from its curve
        self._trip: Trip | None = None  # the monitor's verdict in a tick, for the service's stop (hand-back)
        self.compiling: str | None = None  # the move taken and being compiled (services/move_compiler.py)
        self._to_compile: CompileMove | None = None  # taken in the last command, for the service to hand over

    def own(self) -> None:
        """From now on only the calling thread may change the controller (checked under the suite)."""
        if CHECK_OWNER:
            self._owner = threading.get_ident()

    def __setattr__(self, name: str, value) -> None:
        owner = self.__dict__.get("_owner")
        if owner is not None and threading.get_ident() != owner:
            raise RuntimeError(f"MotorController.{name} written outside its control thread")
        object.__setattr__(self, name, value)

    # ----- inputs ------------------------------------------------------------------------
    @property
    def limits(self):
        return self.drives.limits

    def on_encoders(self, q: np.ndarray, stamp: float) -> None:
        """The latest joint reading (stamp from `clock`), into the feed's slot."""
        self.feed.put(q, stamp)

    def on_drive_torques(self, torques_mNm, stamp: float) -> None:
        """The drives' torque readings (motor side, mNm), for the hand-back on interference."""
        self.torque_rule.reading(torques_mNm, stamp)

    @property
    def q(self) -> np.ndarray | None:
        return self.feed.value[0]

    def fresh(self) -> bool:
        q, stamp = self.feed.value
        return q is not None and self.clock() - stamp <= self.watchdog_s

    def stale_in(self) -> float:
        """Seconds until the latest reading goes stale (≤ 0: stale now), on `clock`."""
        return self.feed.value[1] + self.watchdog_s - self.clock()

    def _error(self, code: str, message: str) -> list[Write]:
        """A refused command, said in last_error; except in FAULT, where last_error is the
        fault's cause until an enable clears it (the motor service logs every refusal)."""
        if self.state != State.FAULT:
            self.last_error = ErrorInfo(code, message)
        return []

    # ----- commands ----------------------------------------------------------------------
    def handle(self, cmd: Command) -> list[Write]:
        """One command in, the writes it needs out."""
        if isinstance(cmd, StateCommand):
            return self._state_command(cmd.command)
        if isinstance(cmd, MoveJp):
            return self._take_move(cmd)
        if isinstance(cmd, MoveCompiled):
            return self._compiled(cmd)
        if isinstance(cmd, ServoJf):
            return self._servo(cmd.effort)
        if isinstance(cmd, Estop):
            return self._fault("ESTOP", cmd.reason or "emergency stop")
        if isinstance(cmd, BusFailure):
            if cmd.code == "STOP_LATCHED" and (self.releasing is not None or self.state == State.FAULT):
                # a target refused after the hand-back's own quick stop, or after the stop that
                # faulted the controller (an e-stop's): the drives are stopped, the cause stands
                return []
            return self._fault(cmd.code, cmd.message) if cmd.fatal else self._error(cmd.code, cmd.message)
        if isinstance(cmd, QuickStopReport):
            if cmd.silent_drives and self.last_error is not None:
                msg = f"{self.last_error.message}; {cmd.silent_drives} drives did not answer"
                self.last_error = ErrorInfo(self.last_error.code, msg)
            return []
        if isinstance(cmd, Refused):
            return self._error(cmd.code, cmd.message)
        if isinstance(cmd, WatchdogStop):  # the drives are stopped; a new sample since changes nothing
            return self._fault("STALE_STATE", cmd.message) if self.state == State.ENABLED else []
        if isinstance(cmd, TubeStop):
            return self._tube_stop(cmd)
        if isinstance(cmd, OrchestratorLost):
            if self.move is not None:
                self.notice = (
                    f"orchestrator lost during move {self.move.move_id}: finishing the certified move, then holding"
                )
            return []
        raise TypeError(f"not a motor command: {cmd!r}")

    def _tube_stop(self, stop: TubeStop) -> list[Write]:
        if self.state != State.ENABLED:  # the drives are stopped; nothing changes
            return []
        if self.releasing is not None:  # a second stop of the same hand-back (both threads saw it)
            self.releasing = HandBack(self.releasing.due, max(self.releasing.stops, stop.stops))
            return []
        if self.move is not None:
            self.move.monitor.told(Trip(stop.message, stop.code, stop.deviation))
        if self.hand_back:
            return self._hand_back(stop)
        return self._fault(stop.code, stop.message)

    def _hand_back(self, stop: TubeStop) -> list[Write]:
        """The drives are quick-stopped; once braked, torque mode with zero effort."""
        brake_s = self.ramps.braking_time(self.limits, self.drives.gear_ratio)
        self.handed_back = None if self.move is None else self.move.move_id
        self.handed_back_tube = None if self.move is None else self.move.monitor.deviation_max
        self.move, self.control, self._trip = None, "torque", None
        self.last_error = ErrorInfo("INTERFERENCE", f"{stop.message}: handed back (torque mode, zero effort)")
        self.releasing = HandBack(self.clock() + brake_s + RELEASE_MARGIN_S, stop.stops)
        return []

    def _state_command(self, cmd: str) -> list[Write]:
        self.releasing, self.compiling = None, None
        if cmd == "enable":
            if not self.fresh():
                return self._error("STALE_STATE", "no fresh encoder data: refusing to enable")
            self.state, self.control, self.last_error, self.move = State.ENABLED, "position", None, None
            return self._configure_and(BusOp.ENABLE_POSITION)
        if cmd == "disable":
            self.state, self.control, self.move = State.DISABLED, "off", None
            return _all(BusOp.DISABLE)
        if cmd == "stop":
            self.move = None
            if self.state == State.ENABLED:
                self.state = State.PAUSED
            return [Write(BusOp.QUICK_STOP_ALL)]
        wanted = {"position_mode": "position", "torque_mode": "torque"}[cmd]
        if self.state != State.ENABLED:
            return self._error("INVALID_STATE", f"{cmd} needs the ENABLED state (now {self.state.value})")
        if self.control == wanted:
            return []  # idempotent: a repeated mode command must not abort a running move
        self.move, self.control = None, wanted
        return self._configure_and(BusOp.ENABLE_POSITION if wanted == "position" else BusOp.ENABLE_TORQUE)

    def _configure_and(self, enable: BusOp) -> list[Write]:
        """Every drive configured (Table A3 ramps and torque limit), then enabled in a mode."""
        self.ramps.configured(self.limits)
        return [w for j in range(3) for w in (Write(BusOp.CONFIGURE, j), Write(enable, j))]

    def _fault(self, code: str, message: str) -> list[Write]:
        self.move, self.releasing, self._trip, self.compiling = None, None, None, None
        self.state = State.FAULT
        self.last_error = ErrorInfo(code, message)
        return [Write(BusOp.QUICK_STOP_ALL)]

    def _take_move(self, msg: MoveJp) -> list[Write]:
        """A move_jp the state allows is taken to be compiled (`take_compile`, off this
        thread); its outcome comes back as MoveCompiled."""
        if self.state != State.ENABLED or self.control != "position":
            return self._error(
                "INVALID_STATE", f"move_jp needs ENABLED position control (now {self.state.value}/{self.control})"
            )
        if self.move is not None:
            return self._error("BUSY", f"move {self.move.move_id} is running")
        if self.compiling is not None:
            return self._error("BUSY", f"move {self.compiling} is being compiled")
        if not self.fresh():
            return self._error("STALE_STATE", "no fresh encoder data")
        self.compiling, self._to_compile = msg.move_id, CompileMove(msg, self.q.copy())
        return []

    def take_compile(self) -> CompileMove | None:
        """The move taken in the last command, once (the service hands it to its compiler)."""
        job, self._to_compile = self._to_compile, None
        return job

    def _compiled(self, done: MoveCompiled) -> list[Write]:
        """A compile's outcome: the move starts if it is still the one taken (a stop, a fault
        or a state command since voided it) and the device is where it was compiled from."""
        if done.move_id != self.compiling:
            return []  # voided meanwhile: said by the command that voided it
        self.compiling = None
        if isinstance(done.outcome, MoveRefused):
            return self._error(done.outcome.code, done.outcome.message)
        if not self.fresh():
            return self._error("STALE_STATE", "no fresh encoder data")
        if np.max(np.abs(self.q - np.asarray(done.q))) > START_DRIFT:
            return self._error("START_MISMATCH", "the device moved while the move was compiled")
        return self.start(done.outcome)

    def compile_now(self, msg: MoveJp) -> list[Write]:
        """Take and compile a move on this thread (the controller's own tests and tools, which
        run no compiler thread)."""
        writes = self.handle(msg)
        if (job := self.take_compile()) is None:
            return writes
        return writes + self.handle(compile_job(job, self.drives, self.certify))

    def start(self, plan: CertifiedMove) -> list[Write]:
        """Run a move compiled and certified from the measured state (motion.compile)."""
        runner = MoveRunner(plan, self.ramps)
        self.move = ActiveMove(plan, runner, MoveMonitor(plan, runner, self.drives.budget))
        self.notice = plan.notice
        self.torque_rule.restart()
        self.last_error = None
        return []

    def _servo(self, effort: list[float]) -> list[Write]:
        if self.state != State.ENABLED or self.control != "torque":
            return self._error("INVALID_STATE", "servo_jf needs ENABLED torque control")
        if not self.fresh():
            return self._error("STALE_STATE", "no fresh encoder data")
        return [Write(BusOp.SET_TORQUE, j, (float(effort[j]),)) for j in range(3)]

    # ----- the control cycle -------------------------------------------------------------
    def tick(self, drives_reached: bool | None = None) -> list[Write]:
        """One control cycle on the latest reading. `drives_reached` answers `wants_drive_status`
        (every drive reports its target reached), read by the caller only when asked."""
        if self.state == State.ENABLED and not self.fresh():
            return self._fault("STALE_STATE", "encoder data stale: motors stopped")
        if self.releasing is not None and self.clock() >= self.releasing.due:
            release, self.releasing = self.releasing, None
            return [Write(BusOp.RELEASE_STOP, None, (release.stops,))] + _all(BusOp.ENABLE_TORQUE)
        mv, (q, stamp) = self.move, self.feed.value
        if mv is None or q is None:
            return []
        now = self.clock()
        trip = mv.monitor.record(q, stamp, now) or self.torque_rule.verdict(mv.move_id, now)
        if trip is not None:
            if self.hand_back:  # the service's stop (the quick stop, then TubeStop back here)
                self._trip = trip
                return []
            return self._fault(trip.code, trip.message)
        writes = mv.runner.targets(now, q, drives_reached)
        if mv.runner.done:
            self.finished, self.handed_back = (self.finished + [mv.move_id])[-FINISHED_KEPT:], None
            self.move = None
        return writes

    def take_trip(self) -> Trip | None:
        """The monitor's verdict from the last tick, once (the service makes its stop)."""
        trip, self._trip = self._trip, None
        return trip

    def targets_out(self, instants: list[float]) -> None:
        """When the targets the last tick sent reached the drives (controller clock, one per target)."""
        if self.move is not None:
            self.move.runner.targets_out(instants)

    def tube_check(self) -> Trip | None:
        """The monitor's verdict on the latest reading, changing nothing: the stop thread asks
        at every reading (the move taken first, then its fields, each read once)."""
        mv, (q, stamp) = self.move, self.feed.value
        if mv is None or q is None or self.state != State.ENABLED:
            return None
        return mv.monitor.check(q, stamp, self.clock())

    def setpoint(self, stamp: float) -> tuple[str, np.ndarray] | None:
        """The running move and where its predicted curve is at `stamp` (CRTK setpoint_js)."""
        mv = self.move
        return None if mv is None else (mv.move_id, mv.runner.setpoint(stamp))

    def wants_drive_status(self) -> bool:
        """Whether the next tick needs to know if every drive reached its target."""
        return self.move is not None and self.move.runner.wants_drive_status

    def snapshot(self) -> OperatingState:
        mv = self.move
        return OperatingState(
            stamp=self.clock(),
            state=self.state.value,
            is_busy=mv is not None,
            control=self.control,
            last_error=self.last_error,
            move_id=mv.move_id if mv else (self.handed_back or (self.finished[-1] if self.finished else None)),
            move_progress=mv.runner.index / len(mv.execution.segments) if mv else (1.0 if self.finished else 0.0),
            tube_deviation=mv.monitor.deviation_max if mv else (self.handed_back_tube if self.handed_back else None),
            tube_radius=mv.plan.radius if mv else None,
            tube_from=mv.plan.tube_from if mv else None,
            strategy=mv.strategy if mv else None,
            notice=self.notice,
        )
