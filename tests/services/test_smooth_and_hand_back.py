"""The motor controller driving the digital twin itself (drivers/sim/twin.py, in process, on a
simulated clock): the `smooth` strategy's streamed targets through the drives' servo loops,
and the hand-back when a hand pushes the handle. The twin's registers are written as the
bus would write them; its joint encoders are read quantised, at their 200 Hz."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest

from drivers.bus_ops import Write
from drivers.config import load_device
from drivers.encoder_protocol import COUNTS_PER_REV
from drivers.sc040b import (
    MODE_OFF,
    MODE_POSITION_RAMP,
    MODE_QUICK_STOP,
    MODE_TORQUE,
    REGISTERS,
    STATUS_TARGET_REACHED,
    table_a3_limits,
    to_words,
)
from drivers.sim.twin import MechanismTwin
from motion.budget import radius_budget
from motion.compile import Drives
from motion.model import Motion
from motion.prediction import plan_execution, stream_accel_raw
from planner.geometry import load_geometry
from schemas.messages import MoveJp, StateCommand
from services.motor_controller import MotorController, State
from services.motor_events import TubeStop

DEVICE = load_device()
GEOMETRY = load_geometry()
HOME = GEOMETRY.q_home
ENCODER_STEP = 2 * math.pi / COUNTS_PER_REV
CONTROL_S, PHYSICS_S, ENCODER_S = 0.005, 0.001, 0.005


class Ok:
    ok, failure = True, None


class TwinBus:
    """The controller's writes applied to the twin's registers, as MotorBus writes them."""

    def __init__(self, twin: MechanismTwin) -> None:
        self.twin = twin
        self.stops = 0
        self.writes: list[Write] = []

    def _write(self, k: int, name: str, value: int) -> None:
        reg = REGISTERS[name]
        assert self.twin.write_register(k, reg.number, to_words(int(value), reg)) is None, (name, value)

    def counts(self, k: int, angle: float) -> int:
        return self.twin._joint_to_counts(k, angle)

    def apply(self, writes: list[Write]) -> None:
        lim = table_a3_limits(DEVICE.motors)
        for w in writes:
            self.writes.append(w)
            k = w.joint
            if w.op == "quick_stop_all":
                self.stops += 1
                for j in range(3):
                    self._write(j, "mode", MODE_QUICK_STOP)
            elif w.op == "configure":
                for name, value in (("ramp_speed_max", lim.ramp_speed_raw), ("ramp_accel_max", lim.ramp_accel_raw)):
                    self._write(k, name, value)
                self._write(k, "ramp_decel_max", lim.ramp_accel_raw)
                self._write(k, "torque_max", lim.torque_max_mNm)
            elif w.op == "enable_position":
                self._write(k, "mode", MODE_POSITION_RAMP)
            elif w.op == "enable_torque":
                self._write(k, "mode", MODE_OFF)
                self._write(k, "target", 0)
                self._write(k, "mode", MODE_TORQUE)
            elif w.op == "disable":
                self._write(k, "mode", MODE_OFF)
            elif w.op == "ramp":
                self._write(k, "ramp_speed_max", w.args[0])
                self._write(k, "ramp_accel_max", w.args[1])
                self._write(k, "ramp_decel_max", w.args[1])
            elif w.op == "move_to":
                self._write(k, "target", self.counts(k, w.args[0]))
            elif w.op == "release_stop":
                assert w.args[0] <= self.stops
            else:
                raise AssertionError(f"unexpected write {w}")

    def reached(self) -> bool:
        return all(self.twin.read_registers(k)[REGISTERS["status"].number] & STATUS_TARGET_REACHED for k in range(3))


class Loop:
    """The motor service's control loop around one controller and the twin, on a simulated clock."""

    def __init__(self, q0=HOME, hand_back: bool = True) -> None:
        self.t = 100.0
        self.twin = MechanismTwin(GEOMETRY, DEVICE, np.asarray(q0, dtype=float).copy())
        self.bus = TwinBus(self.twin)
        drives = Drives(
            table_a3_limits(DEVICE.motors), DEVICE.motors.gear_ratio, Motion.of(DEVICE), radius_budget(DEVICE)
        )
        self.ctl = MotorController(drives, lambda wp, tube=None: Ok(), 0.1, lambda: self.t, hand_back=hand_back)
        self.samples: list[tuple[float, np.ndarray]] = []
        self.trips: list[float] = []
        self.read()
        self.bus.apply(self.ctl.handle(StateCommand(command="enable")))

    def read(self) -> None:
        cal = DEVICE.encoders.calibration
        q = cal.angles(cal.counts(self.twin.encoder_angles()))[:3]
        self.ctl.on_encoders(q, self.t)
        self.samples.append((self.t, q))

    def run(self, seconds: float, until=lambda loop: False, push=None) -> None:
        """Control cycles for `seconds` (or until `until`); `push(t_from_start)` sets the hand's torque."""
        t0 = self.t
        for _ in range(int(round(seconds / CONTROL_S))):
            if push is not None:
                self.twin.external = np.asarray(push(self.t - t0), dtype=float)
            ctl = self.ctl
            self.bus.apply(ctl.tick(self.bus.reached() if ctl.wants_drive_status() else None))
            # the service's monitor stop: the quick stop, then the controller's verdict; from the
            # tick's own check, else from the stop thread's check of the reading
            if (trip := ctl.take_trip() or ctl.tube_check()) is not None:
                self.bus.apply([Write("quick_stop_all")])
                self.trips.append(self.t)
                self.bus.apply(ctl.handle(TubeStop(trip.message, self.bus.stops, "INTERFERENCE", trip.deviation)))
            for _ in range(int(round(CONTROL_S / PHYSICS_S))):
                self.twin.step(PHYSICS_S)
            self.t += CONTROL_S
            self.read()
            if until(self):
                return

    def move(self, goal_deg, strategy="smooth", via_deg=None, **kw) -> MoveJp:
        q = self.samples[-1][1]
        wp = [q.tolist()] + ([np.radians(via_deg).tolist()] if via_deg is not None else [])
        msg = MoveJp(move_id=f"m{len(self.samples)}", waypoints=wp + [np.radians(goal_deg).tolist()], strategy=strategy)
        self.bus.apply(self.ctl.compile_now(msg))
        assert self.ctl.move is not None, self.ctl.last_error
        return msg


GOAL = np.degrees(HOME) + [12.0, -8.0, 6.0]
HAND_STIFFNESS, HAND_DAMPING = 5.0, 0.3  # N m/rad, N m s/rad: a hand holding the handle
VIA = np.degrees(HOME) + [6.0, -6.0, 0.0]


@pytest.mark.parametrize("strategy", ["smooth", "synchronized", "paper"])
def test_every_strategy_runs_on_the_twin_within_its_tube_to_within_an_encoder_step(strategy):
    """The twin's drives are servo loops on the joints' inertia in every position mode; the
    prediction models the same loops, so each strategy's measured state stays near its
    predicted curve and comes to rest within one joint encoder step of the goal."""
    loop = Loop()
    loop.move(GOAL, strategy, via_deg=VIA)
    mv = loop.ctl.move
    loop.run(20.0, until=lambda lp: lp.ctl.move is None)
    assert loop.ctl.move is None and loop.ctl.last_error is None and not loop.trips
    assert mv.strategy == strategy and math.degrees(mv.monitor.deviation_max) < 0.15, math.degrees(
        mv.monitor.deviation_max
    )
    final = loop.samples[-1][1]
    assert np.all(np.abs(final - np.radians(GOAL)) <= ENCODER_STEP + 1e-12)
    assert {loop.twin.drives[k].mode for k in range(3)} == {MODE_POSITION_RAMP}
    assert np.degrees(np.abs(loop.twin.qd).max()) <= 6.9  # (at rest; during the move see below)
    if strategy == "smooth":  # one set of three targets per stream period
        targets = sum(w.op == "move_to" for w in loop.bus.writes)
        assert targets == 3 * len(mv.execution.stream)


def test_a_smooth_move_after_a_synchronized_one_streams_with_the_streams_ramps_and_within_the_speed_limit():
    """`synchronized` scales the drives' ramp registers; a `smooth` move writes them to the
    stream's (Table A3's speed, the stream's acceleration) before its first targets, and the
    drives' ramps then hold every joint within the Table A3 speed limit between the targets."""
    loop = Loop()
    loop.move(VIA, "synchronized")
    loop.run(10.0, until=lambda lp: lp.ctl.move is None)
    lim = table_a3_limits(DEVICE.motors)
    assert any(d.ramp_speed_raw != lim.ramp_speed_raw for d in loop.twin.drives)
    loop.move(GOAL, "smooth")
    fastest = []
    loop.run(10.0, until=lambda lp: fastest.append(np.abs(lp.twin.qd).max()) or lp.ctl.move is None)
    accel_raw = stream_accel_raw(lim, DEVICE.motors.gear_ratio, Motion.of(DEVICE).jerk_max)
    assert loop.ctl.last_error is None and accel_raw < lim.ramp_accel_raw
    assert all((d.ramp_speed_raw, d.ramp_accel_raw) == (lim.ramp_speed_raw, accel_raw) for d in loop.twin.drives)
    assert max(fastest) <= DEVICE.motors.joint_speed_max * 1.03  # the servo loop's own overshoot, under 3 %
    assert np.all(np.abs(loop.samples[-1][1] - np.radians(GOAL)) <= ENCODER_STEP + 1e-12)


@pytest.mark.parametrize("strategy", ["smooth", "synchronized"])
def test_a_push_mid_move_hands_the_device_back_and_the_next_move_starts_where_the_hand_left_it(strategy):
    """A hand pushes joint 3 half a second into a move of joints 1 and 2 (across the motion):
    within a control period of the reading that left the limit the drives quick-stop, then
    go to torque mode with zero effort, so the hand moves the device freely; the state says
    INTERFERENCE. Let go, and the next move starts from there."""
    loop = Loop()
    msg = loop.move(VIA, strategy)
    push = np.array([0.0, 0.0, 0.8])  # N m at the joint, 92 % of the drives' limit, for 80 ms
    # 0.25 s after the push: the trip (60 ms at most, below), then the quick stop's braking
    # from the ramp speed at the gentlest deceleration a ramp has (a stream's: 0.11 s), then torque mode
    loop.run(0.5 + 0.25, push=lambda t: push if 0.5 <= t < 0.58 else np.zeros(3))
    ctl = loop.ctl
    assert loop.trips and ctl.move is None and ctl.releasing is None
    assert ctl.state == State.ENABLED and ctl.control == "torque" and ctl.last_error.code == "INTERFERENCE"
    assert all(d.mode == MODE_TORQUE and d.target == 0 for d in loop.twin.drives)
    assert ctl.snapshot().move_id == msg.move_id and not ctl.snapshot().is_busy  # the state names the move
    # the trip came 60 ms at most after the push's onset: the joint's inertia and servo loop
    # take 10-40 ms to yield the monitor's limit to such a push (0.2 deg; on a `smooth`
    # segment, plus its stream's skew allowance), the quantised reading up to a step more
    assert loop.trips[0] - (loop.samples[0][0] + 0.5) <= 0.060 + 1e-9
    # The hand now leads the handle 3 degrees along joint 3 in half a second (an impedance
    # around its own position): the drives do not resist, so the device follows the hand.
    held = loop.twin.q.copy()

    def hand(t: float) -> np.ndarray:
        lead = held + np.array([0.0, 0.0, math.radians(3.0) * min(t / 0.5, 1.0)])
        return HAND_STIFFNESS * (lead - loop.twin.q) - HAND_DAMPING * loop.twin.qd

    loop.run(0.6, push=hand)
    moved = loop.twin.q - held
    assert abs(moved[2] - math.radians(3.0)) < math.radians(0.3) and np.all(np.abs(moved[:2]) < math.radians(0.1))
    loop.run(1.0, push=lambda t: np.zeros(3))  # let go: friction stops it
    assert np.all(loop.twin.qd == 0.0)
    # the next move, from wherever the hand left the device (as the orchestrator's reset does)
    loop.bus.apply(ctl.handle(StateCommand(command="position_mode")))
    assert ctl.control == "position"
    loop.move(np.degrees(HOME), strategy)
    loop.run(20.0, until=lambda lp: lp.ctl.move is None)
    assert ctl.move is None and ctl.last_error is None
    assert np.all(np.abs(loop.samples[-1][1] - HOME) <= ENCODER_STEP + 1e-12)


def test_a_hand_resting_on_the_handle_does_not_abort_the_move():
    """A light steady torque on every joint (a hand resting, 5 % of the drives' limit) is
    taken up by the servo loops' integral well inside the monitor's limit."""
    loop = Loop()
    rest = 0.05 * DEVICE.motors.joint_torque_max * np.array([1.0, -1.0, 1.0])
    loop.move(GOAL, "smooth", via_deg=VIA)
    mv = loop.ctl.move
    loop.run(20.0, until=lambda lp: lp.ctl.move is None, push=lambda t: rest)
    assert loop.ctl.move is None and loop.ctl.last_error is None and not loop.trips
    assert math.degrees(mv.monitor.deviation_max) < math.degrees(mv.monitor.limit())


def test_without_hand_back_a_push_faults_the_drives_stiff():
    """A device file with hand_back = false (a robot nobody holds): the push that leaves the
    limit stops the move with TUBE_EXCEEDED and the drives stay quick-stopped."""
    loop = Loop(hand_back=False)
    loop.move(VIA, "smooth")
    loop.run(1.0, push=lambda t: np.array([0.0, 0.0, 0.8]) if t >= 0.5 else np.zeros(3))
    assert loop.ctl.state == State.FAULT and loop.ctl.last_error.code == "TUBE_EXCEEDED"
    assert {d.mode for d in loop.twin.drives} == {MODE_QUICK_STOP}


def test_a_drive_held_at_its_torque_limit_hands_the_device_back():
    """The torque readings (the 20 Hz measured feed's) at the limit for torque_limit_hold_s
    during a move: INTERFERENCE, even before the deviation says so."""
    loop = Loop()
    loop.move(GOAL, "smooth")
    loop.run(0.5)
    limit = loop.ctl.limits.torque_max_mNm
    for _ in range(3):  # three readings 50 ms apart, at the limit
        loop.ctl.on_drive_torques([0.0, -limit, 0.0], loop.t)
        loop.run(0.05)
    assert loop.ctl.last_error is not None and loop.ctl.last_error.code == "INTERFERENCE"
    assert "drive 2 at its torque limit" in loop.ctl.last_error.message


def test_a_torque_reading_from_before_a_move_does_not_count_in_it():
    """A drive read at its torque limit before a move (its last reading, say a quick stop's
    braking) and still so at the move's start: the move is not handed back at its first
    cycle, only once the readings stay at the limit for torque_limit_hold_s of the move."""
    loop = Loop()
    limit = loop.ctl.limits.torque_max_mNm
    loop.ctl.on_drive_torques([0.0, -limit, 0.0], loop.t)
    loop.run(0.5)  # at rest: no move to hand back
    loop.move(GOAL, "synchronized")
    loop.run(0.05)
    assert loop.ctl.last_error is None and loop.ctl.move is not None
    for _ in range(3):  # the readings stay at the limit into the move
        loop.ctl.on_drive_torques([0.0, -limit, 0.0], loop.t)
        loop.run(0.05)
    assert loop.ctl.last_error is not None and loop.ctl.last_error.code == "INTERFERENCE"


def test_bench_jerk_short_run():
    """`qspm bench jerk` (the jerk limit's price on the Table 1 resets, predicted) runs end to
    end: every strategy's figures per start, smooth at several jerk limits, the filter said."""
    from tests.conftest import run_cli

    proc = run_cli("bench", "jerk", "--json", timeout=300)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    rows = [r for r in out["rows"] if r["ok"]]
    assert {r["start"] for r in rows} == {1, 2, 3, 4}
    assert {r["strategy"] for r in rows} == {"paper", "synchronized", "smooth"}
    smooth = [r for r in rows if r["strategy"] == "smooth"]
    assert len({r["jerk_max_deg_s3"] for r in smooth}) == 4 and all(r["ratio_to_bound"] > 0.9 for r in rows)
    assert all(r["peak_jerk_over_synchronized"] > 0 for r in smooth)
    assert out["filter"]["window_s"] > 0 and out["filter"]["floor_peak_jerk_deg_s3"] > 0


def test_a_second_stop_of_the_same_hand_back_releases_only_up_to_the_latest_stop():
    """The e-stop thread and the control cycle can both see the reading that left the tube,
    each with its own quick stop: the hand-back then lifts the latch up to the later one, or
    its torque mode would be refused (STOP_LATCHED)."""
    loop = Loop()
    loop.move(VIA, "smooth")
    loop.run(0.3)
    ctl = loop.ctl
    assert ctl.handle(TubeStop("seen by the e-stop thread", 4, "INTERFERENCE")) == []
    assert ctl.handle(TubeStop("seen by the control cycle", 5, "INTERFERENCE")) == []
    assert ctl.releasing.stops == 5 and ctl.last_error.code == "INTERFERENCE"
    loop.t = ctl.releasing.due
    loop.read()  # a fresh reading at that instant (the quick stop's braking outlasts the staleness limit)
    writes = ctl.tick()
    assert writes[0] == Write("release_stop", None, (5,)) and [w.op for w in writes[1:]] == ["enable_torque"] * 3


def test_a_target_refused_by_the_hand_backs_own_latch_does_not_fault():
    """The e-stop thread's tube stop latches the bus while the control thread is writing a set
    of targets: that write is refused (STOP_LATCHED). Handled after the tube stop, it changes
    nothing: the hand-back goes on."""
    from drivers.bus_ops import BusFailure

    loop = Loop()
    loop.move(VIA, "smooth")
    loop.run(0.3)
    ctl = loop.ctl
    ctl.handle(TubeStop("left the tube", 1, "INTERFERENCE"))
    assert ctl.handle(BusFailure("STOP_LATCHED", "target=619 refused: quick-stopped and not enabled since")) == []
    assert ctl.state == State.ENABLED and ctl.last_error.code == "INTERFERENCE" and ctl.releasing is not None


def test_a_hand_script_that_cannot_be_run_is_refused_and_the_last_one_kept(tmp_path):
    """The simulator reads the script in its physics loop: one with a push of no duration
    (it would divide by zero there) or a torque that is not finite is ignored, said in
    `error`, and the hand goes on as before."""
    from drivers.sim.hand import Hand

    script = tmp_path / "hand.json"
    script.write_text(json.dumps({"id": 1, "rest": [0.01, 0.0, 0.0]}))
    hand = Hand(script)
    hand.poll()
    assert hand.error is None and hand.rest[0] == 0.01
    bad = {"after_motion_s": 0.1, "torque": [0.0, 0.0, 0.5], "for_s": 0.0, "hold_s": 0.5}
    for n, doc in enumerate(
        [{"id": 2, "push": bad}, {"id": 3, "rest": [float("nan"), 0, 0]}, {"id": 4, "push": {"torque": [0, 0, 1]}}]
    ):
        script.write_text(json.dumps(doc))
        os.utime(script, (n + 10.0, n + 10.0))  # a change the simulator sees
        hand.poll()
        assert hand.error is not None and hand.push is None and hand.rest[0] == 0.01, doc


def test_a_smooth_stream_is_gentler_at_the_joints_than_synchronized_and_asks_its_ramps_for_no_more():
    """The drive model's own jerk (model_jerk, 20 ms) of a straight move: `smooth` well under
    `synchronized`'s. Streamed through ramps at Table A3's acceleration it was 1.7 times it,
    each drive's trapezoid switching between full acceleration and full braking every target;
    at the stream's acceleration (stream_accel_raw) the reference never asks the ramps for more."""
    from qspm.bench.motion import model_jerk

    lim, gear, motion = table_a3_limits(DEVICE.motors), DEVICE.motors.gear_ratio, Motion.of(DEVICE)
    wp = np.array([HOME, np.radians(GOAL)])
    peak = {}
    for strategy in ("synchronized", "smooth"):
        ex = plan_execution(HOME, wp, strategy, lim, gear, math.radians(0.5), motion)
        peak[strategy] = model_jerk(ex.t, ex.v)["model_peak_jerk_deg_s3"]
    assert peak["smooth"] < 0.6 * peak["synchronized"], peak
    ex = plan_execution(HOME, wp, "smooth", lim, gear, math.radians(0.5), motion)
    ramp_accel = lim.joint_accel(gear) * ex.stream_ramp_raw[1] / lim.ramp_accel_raw
    target_accel = np.abs(np.diff(ex.stream, n=2, axis=0)).max() / ex.stream_period**2
    assert ex.stream_ramp_raw == (lim.ramp_speed_raw, stream_accel_raw(lim, gear, motion.jerk_max))
    assert target_accel <= ramp_accel * 1.001


class LateBus(TwinBus):
    """A bus on which joint 3's streamed targets reach its drive `late` seconds after the
    other two (a loaded host's exchanges one after the other), reporting when each went out."""

    def __init__(self, twin: MechanismTwin, clock, late: float) -> None:
        super().__init__(twin)
        self.clock, self.late = clock, late
        self.pending: list[tuple[float, Write]] = []
        self.went_out: list[float] = []

    def apply(self, writes: list[Write]) -> None:
        now = self.clock()
        for w in writes:
            if w.op == "move_to":
                due = now + (self.late if w.joint == 2 else 0.0)
                self.went_out.append(due)
                if w.joint == 2:
                    self.pending.append((due, w))
                    continue
            super().apply([w])

    def due(self) -> None:
        now = self.clock()
        ready = [w for t, w in self.pending if t <= now + 1e-12]
        self.pending = [(t, w) for t, w in self.pending if t > now + 1e-12]
        super().apply(ready)


@pytest.mark.parametrize("told", [True, False])
def test_a_stream_whose_targets_reach_one_drive_late_is_judged_by_when_they_did(told):
    """Joint 3's targets reach its drive 25 ms after the other two's throughout a `smooth`
    move of all three joints at full speed. Told when each target went out, the monitor
    reads joint 3 that much behind its curve and the move stays well inside its limit; not
    told, the same run strays off its path by the speed times 25 ms across it, on top of
    what the readings' quantisation leaves."""
    loop = Loop()
    bus = LateBus(loop.twin, lambda: loop.t, 0.025)
    loop.bus = bus
    ctl = loop.ctl
    loop.move(np.degrees(HOME) + [12.0, -12.0, 12.0], "smooth")
    strayed = 0.0
    for _ in range(int(6.0 / CONTROL_S)):
        strayed = max(strayed, ctl.move.monitor.deviation_max if ctl.move is not None else 0.0)
        bus.apply(ctl.tick(bus.reached() if ctl.wants_drive_status() else None))
        if bus.went_out:
            if told:
                ctl.targets_out(bus.went_out)
            bus.went_out = []
        assert ctl.take_trip() is None and ctl.tube_check() is None
        for _ in range(int(round(CONTROL_S / PHYSICS_S))):
            bus.due()
            loop.twin.step(PHYSICS_S)
        loop.t += CONTROL_S
        loop.read()
        if ctl.move is None:
            break
    assert ctl.move is None and ctl.last_error is None
    quantised = math.sqrt(3) * ENCODER_STEP / 2  # what the readings' own steps leave (0.076 deg)
    if told:  # 0.074 deg measured
        assert strayed <= quantised + math.radians(0.005), math.degrees(strayed)
    else:  # 0.144 deg measured
        assert strayed > quantised + math.radians(0.05), math.degrees(strayed)


@pytest.mark.timeout(240)
def test_bench_ex3_short_run():
    """`qspm bench ex3` in short (trial 1 and one random move, two strategies, a stack of its
    own): both trials done and measured, the moves' traces start at rest, and `smooth` is
    compared with `synchronized` from the encoder feed."""
    from tests.conftest import run_cli

    proc = run_cli(
        "bench", "ex3", "--strategy", "synchronized,smooth", "--trials", "1", "--ptp", "1", "--port", "17455",
        "--json", timeout=230,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    out = json.loads(proc.stdout)
    rows = {(r["kind"], r["strategy"]): r for r in out["rows"]}
    assert set(rows) == {(k, s) for k in ("trial", "ptp") for s in ("synchronized", "smooth")}
    for row in rows.values():
        assert row["ok"] and row["at_rest_before"] and row["final_within_one_step"], row
        assert row["peak_jerk_deg_s3"] > 0 and row["tube_deviation_deg"] < 0.5, row
    assert out["motion"]["trial"]["smooth"]["peak_jerk_over_synchronized_p50"] > 0
    assert out["filter"]["window_s"] > 0


@pytest.mark.timeout(240)
def test_bench_interference_short_run():
    """`qspm bench interference` in short (two pushes, two push-free resets, `paper`): every
    push and reset accounted for, the next reset after each push done, no false abort."""
    from tests.conftest import run_cli

    proc = run_cli(
        "bench", "interference", "--strategy", "paper", "--n", "2", "--resets", "2", "--seed", "1", "--port", "17455",
        "--json", timeout=230,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    out = json.loads(proc.stdout)
    assert out["strategy"] == "paper" and len(out["pushes"]) == 2 and len(out["free"]) == 2
    assert all(p["next_reset"] == "done" for p in out["pushes"]), out["pushes"]
    summary = out["summary"]
    assert sum(v["push_free_resets"] for v in summary.values()) == 2
    assert all(v["false_aborts"] == 0 for v in summary.values()), summary
