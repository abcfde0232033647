"""The motor controller as a state machine: commands and sensor inputs in, drive writes out.

No Zenoh and no bus in here (ros2_control's lifecycle, CRTK's operating states): `handle`
takes one validated command and returns the writes to send; `tick` runs one control cycle
on the latest inputs and returns writes too. The motor service executes the writes on the
bus in order and reports a failed write back as a `BusFailure`, which faults the machine.

Safety rules, each a transition below:
- a move_jp path is certified again here and must start within 1 degree of the measured state;
- while ENABLED, no encoder sample for `watchdog_s` means quick stop and FAULT;
- an e-stop means quick stop and FAULT; only an explicit `enable` leaves FAULT;
- the bus range-checks every write before it is sent (drivers/motors.py).
Execution strategies (docs/planning.md): `paper` ramps each drive independently to each waypoint and
switches when all joints are within the tolerance; `synchronized` scales each drive's ramp
speed and acceleration per segment so all joints arrive together, following the segments.
`smooth` streams a jerk-limited reference to the drives, one set of targets every stream
period on the controller's clock, each drive's own ramp (Table A3's speed, the stream's
acceleration) between them.
What is certified is the curve the drives will trace (services/trajectory.py predicts it
from the drive model): a `paper` curve that fails falls back to `synchronized`, a `smooth`
one first to `smooth` resting at its via points (said in the state message), and a move
whose curves all fail is refused. The tube deviation (distance of the measured state from
the predicted curve at the same instant) is reported and held to the monitor's limit.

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
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from drivers.drive_model import quick_stop_decel, ramp_limits
from drivers.sc040b import Limits
from planner.tube import nearest_segment
from schemas.messages import ErrorInfo, Estop, MoveJp, OperatingState, ServoJf, StateCommand
from services.execution_tube import START_ZONES, TubeBudget, deviation
from services.trajectory import Execution, Motion, default_motion, plan_execution

START_TOLERANCE = math.radians(1.0)  # a path must start within this of the measured state
FINISHED_KEPT = 16
TORQUE_LIMIT_SHARE = 0.98  # a drive whose torque reads this share of its limit or more is at its limit


class State(enum.Enum):
    DISABLED = "DISABLED"
    ENABLED = "ENABLED"
    PAUSED = "PAUSED"
    FAULT = "FAULT"


@dataclass(frozen=True)
class Write:
    """One bus operation: op is a MotorBus method (`ramp` writes the three ramp registers)."""

    op: str  # configure | enable_position | enable_torque | disable | quick_stop_all | ramp | move_to | set_torque
    joint: int | None = None
    args: tuple = ()


@dataclass(frozen=True)
class BusFailure:
    """A write the bus refused (never sent) or a drive that stopped answering. `fatal` False
    only for a refused torque target: the drives are as they were, so no fault."""

    code: str
    message: str
    fatal: bool = True


@dataclass(frozen=True)
class QuickStopReport:
    """How many drives did not answer an emergency quick stop."""

    silent_drives: int


@dataclass(frozen=True)
class Refused:
    """A message that failed its schema: remembered as the last error, nothing else."""

    code: str
    message: str


@dataclass(frozen=True)
class WatchdogStop:
    """The encoder watchdog quick-stopped the drives (between two control cycles): the
    controller faults, so its state says what the drives are doing."""

    message: str


@dataclass(frozen=True)
class TubeStop:
    """The tube monitor quick-stopped the drives (a reading farther from the predicted curve
    than the limit, or a drive at its torque limit too long): the controller hands the device
    back (with hand_back) or faults. `stops` is the bus's quick-stop count after that stop:
    a hand-back releases the stop latch up to it only, never past a later e-stop's."""

    message: str
    stops: int = 0
    code: str = "TUBE_EXCEEDED"


@dataclass(frozen=True)
class HandBack:
    """A hand-back under way: the drives are braking; at `due` they go to torque mode, zero effort."""

    due: float
    stops: int


Command = StateCommand | MoveJp | ServoJf | Estop | BusFailure | QuickStopReport | Refused | WatchdogStop | TubeStop


@dataclass
class ActiveMove:
    move_id: str
    execution: Execution  # the segments to send and the certified curve
    tolerance: float
    index: int = 0  # the segment being run
    sent: bool = False
    tube: float = 0.0  # the largest deviation measured so far (rad)
    at_last: bool = False  # within tolerance of a goal where the drives must come to rest
    radius: float = 0.0  # the execution tube certified around the curve (rad; 0: the curve alone)
    sent_at: float | None = None  # when the running segment's targets went out (controller clock)
    limits: np.ndarray | None = None  # the tube monitor's limit on each segment (rad; TubeBudget.limits_for)
    tube_from: float = 0.0  # rad from the start where the certified tube begins (a start without room)
    streamed: int = -1  # `smooth`: the last streamed target sent
    stream_late: float = 0.0  # `smooth`: the latest a set of targets went out after it was due (s)
    stream_skipped: int = 0  # `smooth`: sets never sent, a later one due first (a late cycle)
    targets_after: float = 0.0  # the latest a segment's targets went out after the cycle that sent them (s)
    target_skew: float = 0.0  # the widest spread of one set's three targets on the bus (s)
    # `smooth`: how late each joint's targets reached its drive against the set's mean (s), over
    # the last sets (STREAM_OFFSET_SETS): the monitor reads each joint that much behind its curve
    stream_offsets: np.ndarray = field(default_factory=lambda: np.zeros(3))
    offset_history: list = field(default_factory=list)  # the last sets' offsets (s)
    offset_residual: float = 0.0  # the most a set's own offsets differed from those the monitor used (s)

    def limit(self) -> float:
        """The monitor's limit on the running segment (read once: the control thread moves on)."""
        return float(self.limits[min(self.index, len(self.limits) - 1)])

    @property
    def strategy(self) -> str:
        return self.execution.strategy


STREAM_OFFSET_SETS = 3  # a joint's lateness on the bus, averaged over this many sets (the servo's memory)


def distance_to_polyline(q: np.ndarray, wp: np.ndarray) -> float:
    return nearest_segment(q, wp)[1]


def _all(op: str) -> list[Write]:
    return [Write(op, j) for j in range(3)]


def _name(choice: tuple) -> str:
    """A (strategy, blend) candidate as the notice says it."""
    strategy, blend = choice
    return f"{strategy} resting at via points" if blend == 0.0 else strategy


RELEASE_MARGIN_S = 0.02  # after the quick stop's braking time, before the hand-back's torque mode


class MotorController:
    """CRTK operating state, control mode, the active move; all transitions in one place."""

    def __init__(
        self,
        limits: Limits,
        certify: Callable[[np.ndarray], object],
        watchdog_s: float,
        clock: Callable[[], float],
        gear_ratio: float,
        tube: TubeBudget | None = None,
        motion: Motion | None = None,
        hand_back: bool = False,
        torque_limit_hold_s: float = 0.1,
    ) -> None:
        self.limits = limits
        self.motion = default_motion() if motion is None else motion
        self.hand_back = hand_back  # a move left its tube: hand the device back (INTERFERENCE), not fault
        self.torque_limit_hold_s = torque_limit_hold_s
        self.tube = tube  # None: the curve alone is certified and the deviation only reported
        self.gear_ratio = gear_ratio
        self.certify = certify  # (waypoints, tube radii or None) -> certificate with .ok and .failure
        self.watchdog_s = watchdog_s
        self.clock = clock
        self.state = State.DISABLED
        self.control = "off"
        self.last_error: ErrorInfo | None = None
        self.notice: str | None = None  # e.g. the strategy fallback of the current move
        self._ramps: list[tuple[int, int] | None] = [None] * 3  # ramp registers as last written
        self.move: ActiveMove | None = None
        self.finished: list[str] = []  # moves completed (for the state message)
        self._latest: tuple[np.ndarray | None, float] = (None, -math.inf)
        self.releasing: HandBack | None = None  # a hand-back waiting for the drives to brake
        self.handed_back: str | None = None  # the move last handed back (the state names it, as a finished one)
        self.handed_back_tube: float | None = None  # and how far it had strayed from its curve
        self.trip: str | None = None  # why the control cycle wants the tube monitor's stop (hand-back)
        self._at_torque_limit: tuple[float | None, int] = (None, -1)  # since when, which joint

    # ----- inputs ------------------------------------------------------------------------
    def on_encoders(self, q: np.ndarray, stamp: float) -> None:
        """The latest joint reading (stamp from `clock`): one atomic assignment, so the sensor
        thread never waits for the control thread."""
        self._latest = (q, stamp)

    def on_drive_torques(self, torques_mnm, stamp: float) -> None:
        """The drives' torque readings (motor side, mNm; the measured feed's): when one has sat
        at its limit since when, for the hand-back on interference."""
        limit = TORQUE_LIMIT_SHARE * self.limits.torque_max_mNm
        at = [j for j in range(3) if abs(float(torques_mnm[j])) >= limit]
        since, _ = self._at_torque_limit
        self._at_torque_limit = ((since if since is not None else stamp), at[0]) if at else (None, -1)

    @property
    def q(self) -> np.ndarray | None:
        return self._latest[0]

    def fresh(self) -> bool:
        q, stamp = self._latest
        return q is not None and self.clock() - stamp <= self.watchdog_s

    def stale_in(self) -> float:
        """Seconds until the latest reading goes stale (≤ 0: stale now), on `clock`."""
        return self._latest[1] + self.watchdog_s - self.clock()

    def _error(self, code: str, message: str) -> list[Write]:
        """A refused command, said in last_error; except in FAULT, where last_error is the
        fault's cause until an enable clears it (the motor service logs every refusal). A
        junk move_jp handled just after an e-stop once made the state read FAULT with
        INVALID_REQUEST, and the reset the e-stop aborted ended as failed: INVALID_REQUEST."""
        if self.state != State.FAULT:
            self.last_error = ErrorInfo(code, message)
        return []

    # ----- commands ----------------------------------------------------------------------
    def handle(self, cmd: Command) -> list[Write]:
        """One command in, the writes it needs out."""
        if isinstance(cmd, StateCommand):
            return self._state_command(cmd.command)
        if isinstance(cmd, MoveJp):
            return self._start_move(cmd)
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
        if isinstance(cmd, TubeStop):  # likewise
            if self.state != State.ENABLED:
                return []
            if self.releasing is not None:  # a second stop of the same hand-back (both threads saw it)
                self.releasing = HandBack(self.releasing.due, max(self.releasing.stops, cmd.stops))
                return []
            if self.hand_back:
                return self._hand_back(cmd)
            return self._fault(cmd.code, cmd.message)
        raise TypeError(f"not a motor command: {cmd!r}")

    def _hand_back(self, stop: TubeStop) -> list[Write]:
        """The drives are quick-stopped; once braked (the longest a quick stop takes from a
        drive's ramp speed at its ramp's deceleration, as last written), torque mode with zero effort."""
        lim = self.limits
        brake_s = 0.0
        for ramp in self._ramps:
            speed_raw, accel_raw = ramp if ramp is not None else (lim.ramp_speed_raw, lim.ramp_accel_raw)
            v, _, dec = ramp_limits(speed_raw, accel_raw, accel_raw, self.gear_ratio)
            brake_s = max(brake_s, v / quick_stop_decel(dec))
        self.handed_back = None if self.move is None else self.move.move_id
        self.handed_back_tube = None if self.move is None else self.move.tube
        self.move, self.control, self.trip = None, "torque", None
        self.last_error = ErrorInfo("INTERFERENCE", f"{stop.message}: handed back (torque mode, zero effort)")
        self.releasing = HandBack(self.clock() + brake_s + RELEASE_MARGIN_S, stop.stops)
        return []

    def _state_command(self, cmd: str) -> list[Write]:
        self.releasing = None
        if cmd == "enable":
            if not self.fresh():
                return self._error("STALE_STATE", "no fresh encoder data: refusing to enable")
            self.state, self.control, self.last_error, self.move = State.ENABLED, "position", None, None
            return self._configure_and("enable_position")
        if cmd == "disable":
            self.state, self.control, self.move = State.DISABLED, "off", None
            return _all("disable")
        if cmd == "stop":
            self.move = None
            if self.state == State.ENABLED:
                self.state = State.PAUSED
            return [Write("quick_stop_all")]
        wanted = {"position_mode": "position", "torque_mode": "torque"}[cmd]
        if self.state != State.ENABLED:
            return self._error("INVALID_STATE", f"{cmd} needs the ENABLED state (now {self.state.value})")
        if self.control == wanted:
            return []  # idempotent: a repeated mode command must not abort a running move
        self.move, self.control = None, wanted
        return self._configure_and("enable_position" if wanted == "position" else "enable_torque")

    def _configure_and(self, enable: str) -> list[Write]:
        """Every drive configured (Table A3 ramps and torque limit), then enabled in a mode."""
        self._ramps = [(self.limits.ramp_speed_raw, self.limits.ramp_accel_raw)] * 3  # what configure writes
        return [w for j in range(3) for w in (Write("configure", j), Write(enable, j))]

    def _fault(self, code: str, message: str) -> list[Write]:
        self.move, self.releasing, self.trip = None, None, None
        self.state = State.FAULT
        self.last_error = ErrorInfo(code, message)
        return [Write("quick_stop_all")]

    def _start_move(self, msg: MoveJp) -> list[Write]:
        if self.state != State.ENABLED or self.control != "position":
            return self._error(
                "INVALID_STATE", f"move_jp needs ENABLED position control (now {self.state.value}/{self.control})"
            )
        if self.move is not None:
            return self._error("BUSY", f"move {self.move.move_id} is running")
        if not self.fresh():
            return self._error("STALE_STATE", "no fresh encoder data")
        wp = np.asarray(msg.waypoints, dtype=float)
        q = self.q.copy()
        if np.linalg.norm(wp[0] - q) > START_TOLERANCE:
            return self._error("START_MISMATCH", "the path does not start at the measured state")
        # Never move along a curve not certified here: the one the drives will trace.
        ex, radius, zone, failures = self._certified_execution(q, wp, msg.strategy, msg.tolerance)
        if ex is None:
            return self._error("PATH_NOT_CERTIFIED", f"path refused: {'; '.join(failures)}")
        notes = []
        if ex.strategy != msg.strategy:
            notes.append(f"the {msg.strategy} curve is not certified: executing {ex.strategy}")
        if self.tube is not None and radius == 0.0:
            notes.append("the start has no room for a tube (at ∂A3): certified along the curve only")
        elif zone:
            notes.append(
                f"the start has no room for a tube (at ∂A3): in its execution tube from {math.degrees(zone):.0f} deg "
                "after the start, on its curve alone before"
            )
        if failures:
            notes.append(f"({'; '.join(failures)})")
        self.notice = " ".join(notes) or None
        limits = None if self.tube is None else self.tube.limits_for(ex)
        self.move = ActiveMove(msg.move_id, ex, msg.tolerance, radius=radius, limits=limits, tube_from=zone)
        self._at_torque_limit = (None, -1)  # a reading at the limit from before the move is not the move's
        self.last_error = None
        return []

    def _certified_execution(self, q: np.ndarray, wp: np.ndarray, strategy: str, tolerance: float):
        """(execution, tube radius, distance from the start where the tube begins, why each
        earlier choice failed) for the first certified curve of the strategy and then of
        `synchronized`, in its execution tube (with a TubeBudget). A curve without its tube is
        not run, but for a start with no room for a tube (the device left at ∂A3: a reset must
        work from there): then the tube from each of START_ZONES after the start, and last the
        curve alone (radius 0). Without a TubeBudget, the curve alone. Or (None, 0, 0, every failure)."""
        failures: list[str] = []
        # (strategy, blend): `smooth` passes its via points on the fly, then rests at them
        resting = [(strategy, 0.0)] if strategy == "smooth" else []
        strategies = tuple(dict.fromkeys([(strategy, None), *resting, ("synchronized", None)]))
        predicted: dict[tuple, Execution] = {}  # each strategy's curve predicted once, when first needed

        def execution(choice: tuple) -> Execution:
            if choice not in predicted:
                s, blend = choice
                predicted[choice] = plan_execution(
                    q, wp, s, self.limits, self.gear_ratio, tolerance, self.motion, blend=blend
                )
            return predicted[choice]

        def curve_alone():
            for choice in strategies:
                ex = execution(choice)
                cert = self.certify(ex.curve, None)
                if cert.ok:
                    return ex, 0.0, 0.0, failures
                failures.append(f"{_name(choice)} curve: {cert.failure}")
            return None, 0.0, 0.0, failures

        def in_tube(zone: float):
            for choice in strategies:
                ex = execution(choice)
                tube_wp, radii = self.tube.tube_for(ex, self.gear_ratio, start_exempt=zone)
                cert = self.certify(tube_wp, radii)
                if cert.ok:
                    return ex, float(radii.max()), zone, failures
                where = f" from {math.degrees(zone):.0f} deg" if zone else ""
                failures.append(f"{_name(choice)}{where}: {cert.failure}")
            return None

        if self.tube is None:
            return curve_alone()
        if (found := in_tube(0.0)) is not None:
            return found
        if self.certify(q[None, :], np.array([self.tube.room])).ok:
            return None, 0.0, 0.0, failures  # a start with room: its curve runs in its tube or not at all
        for zone in START_ZONES:
            if (found := in_tube(zone)) is not None:
                return found
        return curve_alone()

    def _servo(self, effort: list[float]) -> list[Write]:
        if self.state != State.ENABLED or self.control != "torque":
            return self._error("INVALID_STATE", "servo_jf needs ENABLED torque control")
        if not self.fresh():
            return self._error("STALE_STATE", "no fresh encoder data")
        return [Write("set_torque", j, (float(effort[j]),)) for j in range(3)]

    # ----- the control cycle -------------------------------------------------------------
    def tick(self, drives_reached: bool | None = None) -> list[Write]:
        """One control cycle on the latest reading. `drives_reached` answers `wants_drive_status`
        (every drive reports its target reached), read by the caller only when asked."""
        if self.state == State.ENABLED and not self.fresh():
            return self._fault("STALE_STATE", "encoder data stale: motors stopped")
        if self.releasing is not None and self.clock() >= self.releasing.due:
            release, self.releasing = self.releasing, None
            return [Write("release_stop", None, (release.stops,))] + _all("enable_torque")
        mv, (q, stamp) = self.move, self._latest
        if mv is None or q is None:
            return []
        dev = self._deviation(mv, q, stamp)
        mv.tube = max(mv.tube, dev)
        if self.tube is not None and dev > (limit := mv.limit()):
            return self._tripped(self._tube_message(mv, dev, limit), "TUBE_EXCEEDED")
        if (why := self._torque_limited(mv)) is not None:
            return self._tripped(why, "INTERFERENCE")
        if mv.execution.streamed:
            return self._stream(mv, q, drives_reached)
        segments = mv.execution.segments
        seg = segments[mv.index]
        writes: list[Write] = []
        if not mv.sent:
            writes = self._segment_writes(seg)
            mv.sent = True
            mv.sent_at = self.clock()
        mv.at_last = False
        if np.max(np.abs(q - seg.goal)) <= mv.tolerance:
            last = mv.index + 1 == len(segments)
            rest = last or mv.execution.rest_at_via_points  # the curve was predicted so
            if rest and not drives_reached:
                mv.at_last = True  # wait for every drive to report its target reached
            elif last:
                self._finish(mv)
            else:
                mv.index += 1
                mv.sent, mv.sent_at = False, None  # the next segment's clock starts when its targets go out
        return writes

    def targets_out(self, instants: list[float]) -> None:
        """When the targets a cycle sent reached the drives (controller clock, one per target).
        A segment's clock starts at their mean, and a stream's at its first set's: the cycle
        that decided them stamped an estimate, and the ramp registers written before them (up
        to six exchanges for `synchronized`) put the drives' start a few tens of ms later."""
        mv = self.move
        if mv is None or not instants or mv.sent_at is None:
            return
        mv.target_skew = max(mv.target_skew, max(instants) - min(instants))
        if mv.execution.streamed and len(instants) == 3:
            offsets = np.asarray(instants) - float(np.mean(instants))
            mv.offset_residual = max(mv.offset_residual, float(np.max(np.abs(offsets - mv.stream_offsets))))
            mv.offset_history = (mv.offset_history + [offsets])[-STREAM_OFFSET_SETS:]
            mv.stream_offsets = np.mean(mv.offset_history, axis=0)  # replaced whole: the e-stop thread reads it
        if mv.execution.streamed and mv.streamed != 0:
            return  # later sets run on the first one's clock (their lateness is stream_late)
        mean = float(np.mean(instants))
        mv.targets_after = max(mv.targets_after, mean - mv.sent_at)
        mv.sent_at = mean

    def _tripped(self, why: str, code: str) -> list[Write]:
        """The monitor's verdict in a control cycle: with hand_back, the service's tube stop
        (the quick stop, then TubeStop back here); else a fault."""
        if self.hand_back:
            self.trip = why
            return []
        return self._fault(code, why)

    def _torque_limited(self, mv: ActiveMove) -> str | None:
        """Why the move is interfered with: a drive at its torque limit for torque_limit_hold_s
        of the move (the readings' count starts again with each move)."""
        since, joint = self._at_torque_limit
        if since is None or self.clock() - since < self.torque_limit_hold_s:
            return None
        return f"move {mv.move_id}: drive {joint + 1} at its torque limit for {self.clock() - since:.2f} s"

    def _stream(self, mv: ActiveMove, q: np.ndarray, drives_reached: bool | None) -> list[Write]:
        """`smooth`: the targets due by now on the controller's clock, from the move's start (the
        ramps put at the stream's first); done once the last target is out and every
        drive reports it reached."""
        ex = mv.execution
        writes: list[Write] = []
        if not mv.sent:  # every drive's ramp at the stream's (the prediction's: Execution.stream_ramp_raw)
            speed_raw, accel_raw = ex.stream_ramp_raw
            writes = self._ramp_writes((speed_raw,) * 3, (accel_raw,) * 3)
            mv.sent, mv.sent_at = True, self.clock()
        last = len(ex.stream) - 1
        i = min(int((self.clock() - mv.sent_at) / ex.stream_period), last)
        if i > mv.streamed:
            writes += [Write("move_to", j, (float(ex.stream[i, j]),)) for j in range(3)]
            mv.stream_late = max(mv.stream_late, self.clock() - mv.sent_at - i * ex.stream_period)
            mv.stream_skipped += i - mv.streamed - 1
            mv.streamed = i
            mv.index = int(ex.stream_segment[i])
        mv.at_last = False
        if i == last and np.max(np.abs(q - ex.stream[last])) <= mv.tolerance:
            if not drives_reached:
                mv.at_last = True
            else:
                self._finish(mv)
        return writes

    def _finish(self, mv: ActiveMove) -> None:
        """The move is done: named in the state as the last finished one."""
        self.finished, self.handed_back = (self.finished + [mv.move_id])[-FINISHED_KEPT:], None
        self.move = None

    def tube_exceeded(self) -> str | None:
        """Why the latest reading is outside the running move's tube, or None (the e-stop
        thread asks at every reading; it only reads the controller, which a control cycle
        may change meanwhile: the move taken first, then its fields, each read once)."""
        mv, (q, stamp) = self.move, self._latest
        if self.tube is None or mv is None or q is None or self.state != State.ENABLED:
            return None
        dev, limit = self._deviation(mv, q, stamp), mv.limit()
        if dev <= limit:
            return None
        mv.tube = max(mv.tube, dev)  # (the control thread may write it too: a max either way)
        return self._tube_message(mv, dev, limit)

    def _tube_message(self, mv: ActiveMove, dev: float, limit: float) -> str:
        since = "" if mv.sent_at is None else f", {self.clock() - mv.sent_at:.2f} s after its targets went out"
        return (
            f"move {mv.move_id}: the measured state is {math.degrees(dev):.3f} deg from the predicted curve "
            f"(limit {math.degrees(limit):.3f} deg; segment {mv.index + 1} of {len(mv.execution.segments)}{since})"
        )

    def _deviation(self, mv: ActiveMove, q: np.ndarray, stamp: float) -> float:
        """How far the reading is from the predicted curve at the reading's instant (with a
        TubeBudget; else from the certified curve anywhere). The prediction's clock is put
        in step at every segment's start, and held within the segment's own span: the
        controller switches when the device arrives, which the prediction only estimates."""
        if self.tube is None:
            return distance_to_polyline(q, mv.execution.curve)
        ex, t = mv.execution, self._t_pred(mv, stamp)
        if ex.streamed:  # each joint as if its targets had gone out with the set's mean
            offsets = mv.stream_offsets
            q = q + np.array([np.interp(t, ex.t, ex.v[:, j]) for j in range(3)]) * offsets
        return deviation(ex, t, q, self.tube.window)

    @staticmethod
    def _t_pred(mv: ActiveMove, stamp: float) -> float:
        """The prediction's instant for a reading at `stamp`: a stream's one clock from its
        first targets; a segment's clock from its own targets, held within its span."""
        ex = mv.execution
        if ex.streamed:
            elapsed = 0.0 if mv.sent_at is None else stamp - mv.sent_at
            return min(max(elapsed, 0.0), float(ex.t[-1]))
        index, sent_at = mv.index, mv.sent_at
        start = ex.segment_start(index)
        end = ex.segment_start(index + 1) if index + 1 < len(ex.segments) else float(ex.t[-1])
        elapsed = 0.0 if sent_at is None else stamp - sent_at
        return min(max(start + elapsed, start), end)

    def setpoint(self, stamp: float) -> tuple[str, np.ndarray] | None:
        """The running move and where its predicted curve is at `stamp` (rad, joint side): the
        state the monitor holds the reading to (CRTK setpoint_js); None without a move."""
        mv = self.move
        if mv is None:
            return None
        ex = mv.execution
        t = self._t_pred(mv, stamp)
        return mv.move_id, np.array([np.interp(t, ex.t, ex.q[:, j]) for j in range(3)])

    def _segment_writes(self, seg) -> list[Write]:
        """Ramp registers that change, then the three targets back to back: the drives start
        within a few milliseconds of each other, as the predicted curve assumes."""
        writes = self._ramp_writes(seg.speed_raw, seg.accel_raw)
        return writes + [Write("move_to", j, (float(seg.goal[j]),)) for j in range(3)]

    def _ramp_writes(self, speed_raw, accel_raw) -> list[Write]:
        """The ramp registers of the drives whose registers differ from these (as last written)."""
        writes = []
        for j in range(3):
            ramp = (speed_raw[j], accel_raw[j])
            if self._ramps[j] != ramp:
                writes.append(Write("ramp", j, ramp))
                self._ramps[j] = ramp
        return writes

    def wants_drive_status(self) -> bool:
        """Whether the next tick needs to know if every drive reached its target."""
        return self.move is not None and self.move.at_last

    def snapshot(self) -> OperatingState:
        mv = self.move
        return OperatingState(
            stamp=self.clock(),
            state=self.state.value,
            is_busy=mv is not None,
            control=self.control,
            last_error=self.last_error,
            move_id=mv.move_id if mv else (self.handed_back or (self.finished[-1] if self.finished else None)),
            move_progress=mv.index / len(mv.execution.segments) if mv else (1.0 if self.finished else 0.0),
            tube_deviation=mv.tube if mv else (self.handed_back_tube if self.handed_back else None),
            tube_radius=mv.radius if mv else None,
            tube_from=mv.tube_from if mv else None,
            strategy=mv.strategy if mv else None,
            notice=self.notice,
        )
