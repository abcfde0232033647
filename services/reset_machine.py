"""The reset orchestration as a state machine: events in, actions out, no Zenoh inside.

A reset: wait for a fresh joint reading, ask a planner for a certified path (planner/plan,
like any client), enable the motors in position mode if they are not (each mode change
confirmed by the operating state it produces, since commands on different keys are not
ordered), plan again from where the device now is, send `move_jp`, follow the motor
service's progress, and publish `reset/status` (planning, moving, then done / failed /
aborted). Torque mode is restored afterwards if it was on. A reset requested while one runs
is answered BUSY; every failure is published, none is silent.

The orchestrator service (orchestrator_service.py) feeds `handle` with events and `tick`
with the clock, and carries the returned actions out.
"""

from __future__ import annotations

import enum
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from schemas.messages import ErrorInfo, MoveJp, OperatingState, PlanReply, ResetRequest, ResetStatus, StateCommand

STALE_S = 0.25  # a joint reading older than this is not a start state
FRESH_WAIT_S = 1.5  # how long to wait for a fresh reading (a sensor that just reconnected)
MODE_CHANGE_S = 3.0
ESTOP_HOLDOFF_S = 1.0  # after an e-stop, reset requests are refused for this long
OP_FRESH_S = 0.5  # the motor service publishes its state at 20 Hz: older than this, it is not known
MOVE_START_S = 10.0  # the motor service certifies the path before it starts
SETTLE_S = 0.05  # after the drives report the move done, before the final error is read
PLAN_MARGIN_S = 3.0  # a plan answer later than its timeout plus this is given up on


class Phase(enum.Enum):
    IDLE = "idle"
    PLANNING = "planning"  # waiting for a fresh reading, then for the plan
    ENABLING = "enabling"  # waiting for ENABLED position control
    REPLANNING = "replanning"  # planning again from where the device is after the mode change
    STARTING = "starting"  # move_jp sent, waiting for the motor service to take it
    MOVING = "moving"
    SETTLING = "settling"


# ----- events ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class ResetRequested:
    request: ResetRequest


@dataclass(frozen=True)
class RequestRefused:
    """A reset payload that failed its schema; request_id is its own where it carried a
    well-formed one, so that the refusal reaches the client waiting for it."""

    code: str
    message: str
    request_id: str = "invalid"


@dataclass(frozen=True)
class PlanAnswered:
    request_id: str
    attempt: int
    reply: PlanReply | None
    error: ErrorInfo | None


@dataclass(frozen=True)
class MotorsReported:
    state: OperatingState


@dataclass(frozen=True)
class EstopSeen:
    pass


@dataclass(frozen=True)
class Shutdown:
    """The orchestrator is stopping: a running reset is reported aborted."""


Event = ResetRequested | RequestRefused | PlanAnswered | MotorsReported | EstopSeen | Shutdown


# ----- actions --------------------------------------------------------------------------------
@dataclass(frozen=True)
class Publish:
    status: ResetStatus


@dataclass(frozen=True)
class AskPlanner:
    request_id: str
    attempt: int
    q0: list[float]
    qf: list[float] | None
    timeout: float
    metric: str = "time"


@dataclass(frozen=True)
class SendStateCommand:
    command: StateCommand


@dataclass(frozen=True)
class SendMove:
    move: MoveJp


Action = Publish | AskPlanner | SendStateCommand | SendMove


@dataclass
class _Reset:
    """What the machine knows about the reset it runs."""

    request: ResetRequest
    started: float
    entered: float  # when the current phase began
    attempt: int = 0
    plan_asked: bool = False
    previous_control: str = "off"
    path: list | None = None
    morphology: str | None = None
    tube_deviation: float = 0.0  # rad: the largest the motor state reported for the move
    executed: str | None = None  # the strategy the motors report running
    notice: str | None = None


class ResetMachine:
    """One device's resets, one at a time."""

    def __init__(
        self,
        clock: Callable[[], float],
        reset_timeout_s: float = 120.0,
        plan_timeout_s: float = 2.0,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        self.clock = clock  # monotonic: timeouts and reading ages
        self.wall_clock = wall_clock  # status stamps
        self.reset_timeout_s = reset_timeout_s
        self.plan_timeout_s = plan_timeout_s
        self.phase = Phase.IDLE
        self.op: OperatingState | None = None
        self.op_at = -math.inf  # when the latest operating state arrived (this clock)
        self.restored: tuple[str | None, float] = (None, -math.inf)  # the control mode last restored, and when
        self.estop_at = -math.inf  # when the latest e-stop was seen
        self.run: _Reset | None = None
        self._latest: tuple[np.ndarray | None, float] = (None, -np.inf)

    # ----- inputs ------------------------------------------------------------------------
    def on_encoders(self, q: np.ndarray, stamp: float) -> None:
        """The latest joint reading (stamp from `clock`); sensor-rate, so no event."""
        self._latest = (q, stamp)

    def fresh_q(self) -> np.ndarray | None:
        q, stamp = self._latest
        return None if q is None or self.clock() - stamp > STALE_S else q.copy()

    @property
    def busy(self) -> str | None:
        return None if self.run is None else self.run.request.request_id

    def handle(self, event: Event) -> list[Action]:
        if isinstance(event, ResetRequested):
            return self._requested(event.request)
        if isinstance(event, RequestRefused):
            return [self._status(event.request_id, "failed", error=ErrorInfo(event.code, event.message))]
        if isinstance(event, MotorsReported):
            self.op, self.op_at = event.state, self.clock()
            if event.state.control == self.restored[0]:  # the restored mode confirmed: states are current again
                self.restored = (None, -math.inf)
            return self._on_motors() if self.run is not None else []
        if isinstance(event, PlanAnswered):
            return self._planned(event)
        if isinstance(event, EstopSeen):
            return self._estopped(ErrorInfo("ESTOP", "reset aborted"))
        if isinstance(event, Shutdown):
            return (
                self._end("aborted", ErrorInfo("SHUTDOWN", "the orchestrator stopped")) if self.run is not None else []
            )
        raise TypeError(f"not a reset event: {event!r}")

    def tick(self) -> list[Action]:
        """Timeouts, fresh-reading waits and the settle delay."""
        run = self.run
        if run is None:
            return []
        now = self.clock()
        waited = now - run.entered
        if self.phase in (Phase.PLANNING, Phase.REPLANNING):
            if not run.plan_asked:
                return self._ask_plan(waited)
            if waited > self.plan_timeout_s + PLAN_MARGIN_S:
                return self._end("failed", ErrorInfo("NO_PLANNER", "no planner answered"))
        elif self.phase == Phase.ENABLING and waited > MODE_CHANGE_S:
            return self._end("failed", ErrorInfo("MOTORS", "the motors did not enable in position mode"))
        elif self.phase == Phase.STARTING and waited > MOVE_START_S:
            err = (
                self.op.last_error
                if self.op is not None and self.op.last_error
                else ErrorInfo("MOTORS", "move not started")
            )
            return self._end("failed", err)
        elif self.phase == Phase.MOVING and waited > self.reset_timeout_s:
            stop = SendStateCommand(StateCommand(command="stop"))
            return [stop, *self._end("failed", ErrorInfo("TIMEOUT", f"not done in {self.reset_timeout_s} s"))]
        elif self.phase == Phase.SETTLING and waited >= SETTLE_S:
            return self._done()
        return []

    # ----- transitions -----------------------------------------------------------------------
    def _requested(self, req: ResetRequest) -> list[Action]:
        if self.run is not None:
            return [self._status(req.request_id, "failed", error=ErrorInfo("BUSY", f"reset {self.busy} is running"))]
        if self.clock() - self.estop_at < ESTOP_HOLDOFF_S:
            # E-stops travel at real-time priority and overtake what was sent before them: a
            # reset arriving just after one may have been asked before it, and must not move.
            msg = (
                f"an e-stop {self.clock() - self.estop_at:.2f} s ago; resets are taken again after {ESTOP_HOLDOFF_S} s"
            )
            return [self._status(req.request_id, "failed", error=ErrorInfo("ESTOP_HOLDOFF", msg))]
        now = self.clock()
        self.run = _Reset(req, now, now)
        self.phase = Phase.PLANNING
        return [self._status(req.request_id, "planning", strategy=req.strategy), *self.tick()]

    def _enter(self, phase: Phase) -> None:
        self.phase = phase
        assert self.run is not None
        self.run.entered = self.clock()
        self.run.plan_asked = False

    def _ask_plan(self, waited: float) -> list[Action]:
        run = self.run
        q = self.fresh_q()
        if q is None:
            if waited > FRESH_WAIT_S:
                return self._end("failed", ErrorInfo("STALE_STATE", "no fresh encoder data"))
            return []
        run.attempt += 1
        run.plan_asked = True
        target = None if run.request.target is None else list(run.request.target)
        return [
            AskPlanner(run.request.request_id, run.attempt, q.tolist(), target, self.plan_timeout_s, run.request.metric)
        ]

    def _planned(self, ans: PlanAnswered) -> list[Action]:
        run = self.run
        if run is None or ans.request_id != run.request.request_id or ans.attempt != run.attempt:
            return []  # an answer to a reset that has ended, or to an earlier attempt
        if self.phase not in (Phase.PLANNING, Phase.REPLANNING):
            return []
        if ans.reply is None:
            return self._end("failed", ans.error or ErrorInfo("NO_PATH", "no plan"))
        run.path, run.morphology = ans.reply.waypoints, ans.reply.morphology
        if self.phase == Phase.REPLANNING:
            return self._send_move()
        # A motor state that has not been heard of lately is not believed (after a router
        # restart it may predate it): the drives are then enabled again, which is harmless.
        op = self.op if self.clock() - self.op_at <= OP_FRESH_S else None
        run.previous_control = op.control if op is not None else "off"
        restored, at = self.restored
        if restored is not None and self.clock() - at <= OP_FRESH_S:
            # a state sent before the motors took the mode this machine restored says the old one
            run.previous_control = restored
        state = op.state if op is not None else "DISABLED"
        # Mode changes only when needed, each confirmed by the state it produces.
        if state != "ENABLED":
            self._enter(Phase.ENABLING)
            return [SendStateCommand(StateCommand(command="enable"))]  # enables in position control
        if run.previous_control != "position":
            self._enter(Phase.ENABLING)
            return [SendStateCommand(StateCommand(command="position_mode"))]
        self._enter(Phase.REPLANNING)
        return self.tick()

    def _send_move(self) -> list[Action]:
        run = self.run
        self._enter(Phase.STARTING)
        rid, strategy = run.request.request_id, run.request.strategy
        return [
            SendMove(MoveJp(move_id=rid, waypoints=run.path, strategy=strategy)),
            self._status(rid, "moving", path=run.path, morphology=run.morphology, strategy=strategy),
        ]

    def _on_motors(self) -> list[Action]:
        op, run = self.op, self.run
        if self.phase == Phase.ENABLING and op.state == "ENABLED" and op.control == "position":
            # Re-plan from where the device is now (switching modes may have moved it a hair).
            self._enter(Phase.REPLANNING)
            return self.tick()
        if self.phase == Phase.STARTING and op.move_id == run.request.request_id:
            self._enter(Phase.MOVING)  # busy, or (a short move) already done
        if self.phase == Phase.MOVING:
            if op.tube_deviation is not None:
                run.tube_deviation = max(run.tube_deviation, op.tube_deviation)
            if op.move_id == run.request.request_id and op.strategy is not None:
                run.executed, run.notice = op.strategy, op.notice
            if op.last_error is not None and op.last_error.code == "INTERFERENCE":
                # a hand moved the device off its curve: handed back to it, the reset is over
                return self._end("aborted", op.last_error, tube_deviation=run.tube_deviation)
            if op.state in ("FAULT", "PAUSED", "DISABLED"):
                err = op.last_error or ErrorInfo("MOTORS", f"motors went {op.state}")
                # (the motors' word of an e-stop can come before the e-stop's own)
                if err.code == "ESTOP":
                    return self._estopped(err)
                # the monitor stopped a move that left its tube: the motion was cut short, as by an e-stop
                return self._end("aborted" if err.code in ("TUBE_EXCEEDED", "INTERFERENCE") else "failed", err)
            if op.move_id == run.request.request_id and not op.is_busy:
                self._enter(Phase.SETTLING)
        return []

    def _estopped(self, err: ErrorInfo) -> list[Action]:
        """An e-stop, heard from itself or from the motors' fault: the hold-off starts now,
        and a reset under way is aborted."""
        self.estop_at = self.clock()
        return self._end("aborted", err) if self.run is not None else []

    def _done(self) -> list[Action]:
        run = self.run
        q = self.fresh_q()
        target = np.asarray(run.path[-1])
        out: list[Action] = []
        if run.previous_control == "torque":
            out.append(SendStateCommand(StateCommand(command="torque_mode")))
            self.restored = ("torque", self.clock())  # what the motors will say: a reset right after must know
        return out + self._end(
            "done",
            None,
            duration_s=self.clock() - run.started,
            final_error=None if q is None else (q - target).tolist(),
            tube_deviation=run.tube_deviation,
        )

    def _end(self, phase: str, error: ErrorInfo | None, **fields) -> list[Action]:
        run = self.run
        self.run, self.phase = None, Phase.IDLE
        kw = dict(path=run.path, strategy=run.executed or run.request.strategy, notice=run.notice)
        if run.morphology is not None:
            kw["morphology"] = run.morphology
        kw.update(fields)
        return [self._status(run.request.request_id, phase, error=error, **kw)]

    def _status(self, rid: str, phase: str, **fields) -> Publish:
        return Publish(ResetStatus(request_id=rid, phase=phase, stamp=self.wall_clock(), **fields))
