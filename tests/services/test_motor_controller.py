"""The motor controller state machine with a fake bus and a fake clock: every transition in
milliseconds, no Zenoh, no drives."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.bus_ops import BusFailure, QuickStopReport, Write
from drivers.config import load_device
from drivers.drive_model import ramp_limits, ramp_step
from drivers.sc040b import table_a3_limits
from motion.compile import Drives
from motion.model import Motion
from motion.prediction import plan_execution
from planner.polyline import distance_to_polyline
from schemas.messages import Estop, MoveJp, ServoJf, StateCommand
from services.motor_controller import MotorController, State
from services.motor_events import Refused, WatchdogStop

HOME = np.radians([-45.0, 11.9, -101.9])
LIMITS = table_a3_limits(load_device().motors)
GEAR = load_device().motors.gear_ratio
MOTION = Motion.of(load_device())


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


@dataclass
class Cert:
    ok: bool
    failure: str | None = None


class FakeBus:
    """Drives that run the drive model (drivers.drive_model.ramp_step) at their ramp registers
    toward their targets; quick stop freezes them. Records every write; drives listed in
    `silent` do not answer."""

    def __init__(self, q: np.ndarray) -> None:
        self.q = q.astype(float).copy()
        self.v = np.zeros(3)
        self.target = self.q.copy()
        self.speed = [LIMITS.ramp_speed_raw] * 3
        self.accel = [LIMITS.ramp_accel_raw] * 3
        self.writes: list[Write] = []
        self.silent: set[int] = set()

    def apply(self, writes: list[Write]) -> list:
        """As the motor service's executor does: in order, failures become events."""
        for w in writes:
            self.writes.append(w)
            if w.op == "quick_stop_all":
                self.target = self.q.copy()
                self.v[:] = 0.0
                if self.silent:
                    return [QuickStopReport(len(self.silent))]
            elif w.op == "ramp":
                self.speed[w.joint], self.accel[w.joint] = w.args
            elif w.op == "move_to":
                if w.joint in self.silent:
                    return [BusFailure("NO_ANSWER", f"slave {w.joint + 1} did not answer")]
                self.target[w.joint] = w.args[0]
        return []

    def advance(self, dt: float) -> None:
        for _ in range(5):  # the drive model at a fifth of the control period
            for j in range(3):
                lim = ramp_limits(self.speed[j], self.accel[j], self.accel[j], GEAR)
                self.q[j], self.v[j] = ramp_step(self.q[j], self.v[j], self.target[j], *lim, dt / 5)

    def reached(self) -> bool:
        return bool(np.allclose(self.q, self.target, atol=1e-9))


def make(certified=True, q=HOME, certify=None, budget=None):
    clock = FakeClock()
    bus = FakeBus(q)
    certify = certify or (lambda wp, tube=None: Cert(certified, None if certified else "self_collision"))
    ctl = MotorController(Drives(LIMITS, GEAR, MOTION, budget), certify, 0.1, clock)
    ctl.on_encoders(bus.q.copy(), clock())
    return ctl, bus, clock


def run(ctl, bus, clock, seconds, dt=0.01):
    """The control loop: tick, execute, let the fake drives move, deliver a reading."""
    for _ in range(int(seconds / dt)):
        events = bus.apply(ctl.tick(bus.reached() if ctl.wants_drive_status() else None))
        for ev in events:
            bus.apply(ctl.handle(ev))
        clock.t += dt
        bus.advance(dt)
        ctl.on_encoders(bus.q.copy(), clock())
        if ctl.move is None:
            return


def enable(ctl, bus):
    bus.apply(ctl.handle(StateCommand(command="enable")))
    assert ctl.state == State.ENABLED and ctl.control == "position"


def test_enable_needs_fresh_data_then_configures_every_drive():
    ctl, bus, clock = make()
    clock.t += 0.5  # the last reading is now stale
    assert ctl.handle(StateCommand(command="enable")) == []
    assert ctl.state == State.DISABLED and ctl.last_error.code == "STALE_STATE"
    ctl.on_encoders(bus.q.copy(), clock())
    writes = ctl.handle(StateCommand(command="enable"))
    assert [(w.op, w.joint) for w in writes] == [(op, j) for j in range(3) for op in ("configure", "enable_position")]
    assert ctl.state == State.ENABLED and ctl.last_error is None


def test_a_certified_move_runs_to_its_end():
    ctl, bus, clock = make()
    enable(ctl, bus)
    goal = HOME + np.radians([3.0, -2.0, 1.0])
    assert (
        bus.apply(ctl.compile_now(MoveJp(move_id="m1", waypoints=[HOME.tolist(), goal.tolist()], strategy="paper")))
        == []
    )
    assert ctl.move is not None and ctl.snapshot().is_busy
    run(ctl, bus, clock, 5.0)
    assert ctl.move is None and np.allclose(bus.q, goal)
    snap = ctl.snapshot()
    assert snap.move_id == "m1" and not snap.is_busy and snap.move_progress == 1.0 and snap.state == "ENABLED"


def test_synchronized_scales_every_ramp_by_the_joints_share():
    ctl, bus, clock = make()
    enable(ctl, bus)
    goal = HOME + np.radians([4.0, -2.0, 1.0])
    ctl.compile_now(MoveJp(move_id="s", waypoints=[HOME.tolist(), goal.tolist()], strategy="synchronized"))
    writes = ctl.tick()
    ramps = {w.joint: w.args for w in writes if w.op == "ramp"}
    assert 0 not in ramps  # the slowest joint keeps the full limits `enable` configured
    assert [w.op for w in writes][-3:] == ["move_to"] * 3  # the targets last, back to back
    # Rounded up, so no joint is slower than the slowest joint's own trapezoid.
    assert ramps[1][0] == math.ceil(LIMITS.ramp_speed_raw * 0.5) and ramps[2][0] == math.ceil(
        LIMITS.ramp_speed_raw * 0.25
    )
    assert [w.args[0] for w in writes if w.op == "move_to"] == pytest.approx(goal.tolist())


def test_refused_moves_leave_the_drives_alone():
    ctl, bus, clock = make(certified=False)
    path = [HOME.tolist(), (HOME + 0.05).tolist()]
    assert ctl.compile_now(MoveJp(move_id="x", waypoints=path)) == []
    assert ctl.last_error.code == "INVALID_STATE"  # not enabled yet
    enable(ctl, bus)
    assert ctl.compile_now(MoveJp(move_id="x", waypoints=path)) == []
    assert ctl.last_error.code == "PATH_NOT_CERTIFIED" and ctl.move is None
    far = [(HOME + math.radians(2.0)).tolist(), HOME.tolist()]
    assert ctl.compile_now(MoveJp(move_id="y", waypoints=far)) == []
    assert ctl.last_error.code == "START_MISMATCH"
    assert ctl.handle(ServoJf(effort=[0.0, 0.0, 0.0])) == [] and ctl.last_error.code == "INVALID_STATE"
    assert not [w for w in bus.writes if w.op in ("move_to", "set_torque")]


def test_stale_encoder_data_mid_move_quick_stops_and_faults():
    ctl, bus, clock = make()
    enable(ctl, bus)
    ctl.compile_now(MoveJp(move_id="m", waypoints=[HOME.tolist(), (HOME + math.radians(5)).tolist()]))
    bus.apply(ctl.tick())
    clock.t += 0.11  # no reading for longer than the watchdog
    writes = ctl.tick()
    assert writes == [Write("quick_stop_all")]
    assert ctl.state == State.FAULT and ctl.last_error.code == "STALE_STATE" and ctl.move is None


def test_a_watchdog_stop_faults_an_enabled_controller_even_after_a_new_reading():
    """The watchdog thread quick-stopped the drives; a reading that arrives before the
    control cycle takes the stop must not leave the controller ENABLED over stopped drives."""
    ctl, bus, clock = make()
    assert ctl.handle(WatchdogStop("stale")) == [] and ctl.state == State.DISABLED  # nothing to stop
    enable(ctl, bus)
    clock.t += 0.11
    assert ctl.stale_in() < 0
    ctl.on_encoders(HOME.copy(), clock.t)  # fresh again
    assert ctl.stale_in() > 0
    assert ctl.handle(WatchdogStop("stale")) == [Write("quick_stop_all")]
    assert ctl.state == State.FAULT and ctl.last_error.code == "STALE_STATE"


def test_estop_keeps_its_reason_and_counts_silent_drives():
    """The e-stop message once dropped the silent-drive count whenever a reason was given."""
    ctl, bus, clock = make()
    enable(ctl, bus)
    bus.silent = {2}
    events = bus.apply(ctl.handle(Estop(reason="surgeon pressed the pedal")))
    for ev in events:
        bus.apply(ctl.handle(ev))
    assert ctl.state == State.FAULT
    assert ctl.last_error.code == "ESTOP"
    assert ctl.last_error.message == "surgeon pressed the pedal; 1 drives did not answer"
    bus.silent = set()
    bus.apply(ctl.handle(Estop()))
    assert ctl.last_error.message == "emergency stop"
    # Only an explicit enable leaves FAULT; what is refused meanwhile leaves the cause.
    assert ctl.handle(StateCommand(command="position_mode")) == [] and ctl.state == State.FAULT
    ctl.handle(Refused("INVALID_REQUEST", "MoveJp: malformed payload"))
    assert ctl.last_error.code == "ESTOP" and ctl.state == State.FAULT
    enable(ctl, bus)
    assert ctl.last_error is None
    ctl.handle(Refused("INVALID_REQUEST", "MoveJp: malformed payload"))
    assert ctl.last_error.code == "INVALID_REQUEST" and ctl.state == State.ENABLED


def test_a_drive_that_stops_answering_faults_the_controller():
    ctl, bus, clock = make()
    enable(ctl, bus)
    bus.silent = {1}
    ctl.compile_now(MoveJp(move_id="m", waypoints=[HOME.tolist(), (HOME + math.radians(2)).tolist()]))
    events = bus.apply(ctl.tick())
    assert events and isinstance(events[0], BusFailure)
    assert bus.apply(ctl.handle(events[0])) == [QuickStopReport(1)]
    assert ctl.state == State.FAULT and ctl.last_error.code == "NO_ANSWER" and ctl.move is None


def test_mode_commands_are_idempotent_and_torque_needs_torque_mode():
    ctl, bus, clock = make()
    enable(ctl, bus)
    ctl.compile_now(MoveJp(move_id="m", waypoints=[HOME.tolist(), (HOME + math.radians(2)).tolist()]))
    assert ctl.handle(StateCommand(command="position_mode")) == [] and ctl.move is not None  # no abort
    writes = ctl.handle(StateCommand(command="torque_mode"))
    assert ctl.control == "torque" and ctl.move is None and Write("enable_torque", 0) in writes
    assert ctl.handle(ServoJf(effort=[0.1, 0.0, -0.1])) == [
        Write("set_torque", j, (e,)) for j, e in enumerate([0.1, 0.0, -0.1])
    ]
    # A refused torque (the bus's limit) is an error, not a fault: nothing was sent.
    ctl.handle(BusFailure("OUT_OF_RANGE", "torque beyond the limit", fatal=False))
    assert ctl.state == State.ENABLED and ctl.last_error.code == "OUT_OF_RANGE"
    ctl.handle(Refused("INVALID_REQUEST", "bad payload"))
    assert ctl.last_error.code == "INVALID_REQUEST" and ctl.state == State.ENABLED


def test_stop_pauses_and_disable_turns_every_drive_off():
    ctl, bus, clock = make()
    enable(ctl, bus)
    assert ctl.handle(StateCommand(command="stop")) == [Write("quick_stop_all")] and ctl.state == State.PAUSED
    assert ctl.handle(StateCommand(command="disable")) == [Write("disable", j) for j in range(3)]
    assert ctl.state == State.DISABLED and ctl.control == "off"


def test_the_certified_curve_is_the_one_the_drives_trace_with_a_fallback():
    """A certifier that accepts only curves within 0.5 deg of the straight segment: the paper
    curve of this move bends by several degrees, so the move runs synchronized and says so;
    a certifier that accepts nothing refuses the move."""
    goal = HOME + np.radians([20.0, -5.0, 2.0])
    seen = []

    def near_segment(curve, tube=None):
        seen.append(curve)
        dev = max(distance_to_polyline(p, np.vstack([HOME, goal])) for p in curve)
        return Cert(dev <= math.radians(0.5), f"{math.degrees(dev):.2f} deg off the segment")

    ctl, bus, clock = make(certify=near_segment)
    enable(ctl, bus)
    ctl.compile_now(MoveJp(move_id="f", waypoints=[HOME.tolist(), goal.tolist()], strategy="paper"))
    assert len(seen) == 2 and ctl.move is not None and ctl.move.strategy == "synchronized"
    snap = ctl.snapshot()
    assert snap.strategy == "synchronized" and "paper curve is not certified" in snap.notice
    run(ctl, bus, clock, 10.0)
    assert ctl.move is None and np.allclose(bus.q, goal)

    ctl, bus, clock = make(certified=False)
    enable(ctl, bus)
    ctl.compile_now(MoveJp(move_id="g", waypoints=[HOME.tolist(), goal.tolist()], strategy="paper"))
    assert ctl.move is None and ctl.last_error.code == "PATH_NOT_CERTIFIED" and "synchronized" in ctl.last_error.message


def test_measured_motion_stays_on_the_predicted_curve():
    """The fake drives run the same trapezoid model the prediction uses: the tube deviation
    against the certified curve stays within encoder resolution, for both strategies."""
    goal = HOME + np.radians([12.0, -4.0, 7.0])
    for strategy in ("paper", "synchronized"):
        ctl, bus, clock = make()
        enable(ctl, bus)
        ctl.compile_now(MoveJp(move_id=strategy, waypoints=[HOME.tolist(), goal.tolist()], strategy=strategy))
        mv = ctl.move
        run(ctl, bus, clock, 10.0)
        assert ctl.move is None and math.degrees(mv.monitor.deviation_max) < 0.1, (
            strategy,
            math.degrees(mv.monitor.deviation_max),
        )


@settings(max_examples=25, deadline=None)
@given(
    points=st.lists(st.tuples(*[st.floats(-60.0, 60.0)] * 3), min_size=2, max_size=5),
    offset_deg=st.tuples(*[st.floats(-0.5, 0.5)] * 3),
    strategy=st.sampled_from(["paper", "synchronized", "smooth"]),
    tolerance_deg=st.sampled_from([0.05, 0.5, 1.0]),
)
def test_the_compiled_prediction_is_the_drive_model_interpreted(points, offset_deg, strategy, tolerance_deg):
    """motion.prediction compiles its simulation loops and the drive model (ramp_step and
    servo_step) with numba; the same loops run by Python over drivers.drive_model itself (the
    model the simulated device moves by) give the same samples, bit for bit."""
    import motion.prediction as prediction
    from drivers.drive_model import servo_step

    wp = np.radians(np.array(points))
    q0 = wp[0] + np.radians(offset_deg)
    motion = MOTION
    servo = np.asarray(motion.servo)
    if strategy == "smooth":
        ex = plan_execution(q0, wp, strategy, LIMITS, GEAR, math.radians(tolerance_deg), motion)
        full = ramp_limits(LIMITS.ramp_speed_raw, LIMITS.ramp_accel_raw, LIMITS.ramp_accel_raw, GEAR)
        t, q, v, seg = prediction.predict_stream(q0, ex.stream, ex.stream_period, motion.servo, full)
        per_target = math.ceil(ex.stream_period / prediction.DT_S - 1e-9)
        dt = ex.stream_period / per_target
        loop = prediction._simulate_stream
        args = (q0, ex.stream, dt, per_target, round(prediction.CONTROL_PERIOD_S / dt), int(600 / dt), servo)
        args += (np.asarray(full),)
        goal = ex.stream[-1]
    else:
        segments = prediction.segments_for(q0, wp, strategy, LIMITS)
        t, q, v, seg = prediction.predict(
            q0, segments, math.radians(tolerance_deg), GEAR, strategy == "synchronized", servo=motion.servo
        )
        goals = np.array([s.goal for s in segments])
        limits = np.array([[ramp_limits(v, a, a, GEAR) for v, a in zip(s.speed_raw, s.accel_raw)] for s in segments])
        per_check = max(1, round(prediction.CONTROL_PERIOD_S / prediction.DT_S))
        args = (
            q0,
            goals,
            limits,
            math.radians(tolerance_deg),
            strategy == "synchronized",
            prediction.DT_S,
            per_check,
            int(prediction.MAX_DURATION_S / prediction.DT_S),
            servo,
        )
        loop = prediction._simulate
        goal = wp[-1]
    # the loops' callees, interpreted: the drive model itself and the helpers over it
    swapped = {"_ramp_step": ramp_step, "_servo_step": servo_step}
    swapped |= {name: getattr(prediction, name).py_func for name in ("_servo_all", "_reached", "_grow", "_record")}
    compiled = {name: getattr(prediction, name) for name in swapped}
    try:
        for name, f in swapped.items():
            setattr(prediction, name, f)
        t_py, q_py, v_py, k_py = loop.py_func(*args)
    finally:
        for name, f in compiled.items():
            setattr(prediction, name, f)
    assert np.array_equal(t, t_py) and np.array_equal(q, q_py)
    assert np.array_equal(v, v_py) and np.array_equal(seg, k_py)
    # within a motor count of the goal, the speed reading 0 (what the drives report as target reached)
    assert np.all(np.abs(q[-1] - goal) < 2 * servo[7]) and np.all(np.abs(v[-1]) < servo[8])
    assert t[-1] < prediction.MAX_DURATION_S


def _tube_controller(certify=None):
    """A controller with the device's execution tube (the motor service's own budget)."""
    from motion.budget import radius_budget

    return make(certify=certify, budget=radius_budget(load_device()))


def test_a_move_followed_within_its_tube_runs_to_its_end_and_says_its_radius():
    """The fake drives run the prediction's own model: the deviation at the same instant is
    far below the limit through both strategies' segments, via points included, and the
    state names the tube certified around the move."""
    seen = []

    def certify(wp, tube=None):
        seen.append(tube)
        return Cert(True)

    for strategy in ("paper", "synchronized"):
        ctl, bus, clock = _tube_controller(certify)
        enable(ctl, bus)
        wps = [HOME, HOME + np.radians([8.0, -3.0, 4.0]), HOME + np.radians([2.0, 5.0, -6.0])]
        ctl.compile_now(MoveJp(move_id=strategy, waypoints=[w.tolist() for w in wps], strategy=strategy))
        mv = ctl.move
        assert (
            mv is not None and mv.plan.radius > ctl.drives.budget.limit and ctl.snapshot().tube_radius == mv.plan.radius
        )
        assert seen[-1] is not None and seen[-1][0] == 0.0  # none asked for at the start (planner/tube.py)
        run(ctl, bus, clock, 20.0)
        assert ctl.move is None and ctl.state == State.ENABLED, ctl.last_error
        assert mv.monitor.deviation_max < ctl.drives.budget.limit / 2, (
            strategy,
            math.degrees(mv.monitor.deviation_max),
        )


@pytest.mark.parametrize("told", [True, False])
def test_a_segments_clock_starts_when_its_targets_reached_the_drives(told):
    """The cycle that sends a segment stamps its clock, but its targets reach the drives
    later (the ramp registers go first, six exchanges for `synchronized`; a loaded host adds
    more). Told when they went out (`targets_out`, as the motor service does), the monitor
    compares the reading with the prediction from then, and the move runs to its end; not
    told, a 0.12 s delay is beyond the window and the same move is stopped as off its curve."""
    ctl, bus, clock = _tube_controller()
    enable(ctl, bus)
    goal = HOME + np.radians([8.0, -5.0, 3.0])
    ctl.compile_now(MoveJp(move_id="late", waypoints=[HOME.tolist(), goal.tolist()], strategy="synchronized"))
    for _ in range(1000):
        writes = ctl.tick(bus.reached() if ctl.wants_drive_status() else None)
        bus.apply([w for w in writes if w.op != "move_to"])
        if targets := [w for w in writes if w.op == "move_to"]:
            clock.t += 0.12  # the writes before them took this long: the drives still at rest
            bus.advance(0.12)
            bus.apply(targets)
            if told:
                ctl.targets_out([clock()] * len(targets))
        if ctl.move is None or ctl.state == State.FAULT:
            break
        clock.t += 0.01
        bus.advance(0.01)
        ctl.on_encoders(bus.q.copy(), clock())
    if told:
        assert ctl.move is None and ctl.state == State.ENABLED and ctl.last_error is None, ctl.last_error
        assert np.allclose(bus.q, goal)
    else:
        assert ctl.state == State.FAULT and ctl.last_error.code == "TUBE_EXCEEDED", ctl.last_error


def test_a_device_that_leaves_its_tube_is_stopped_with_tube_exceeded():
    """A drive that lags (a hand on the handle, a stuck joint): once the reading is farther
    from the predicted curve at that instant than the limit, the next cycle quick-stops and
    faults with TUBE_EXCEEDED; the deviation never got far past the limit."""
    ctl, bus, clock = _tube_controller()
    enable(ctl, bus)
    goal = HOME + np.radians([10.0, 0.0, 0.0])
    ctl.compile_now(MoveJp(move_id="held", waypoints=[HOME.tolist(), goal.tolist()], strategy="synchronized"))
    worst = 0.0
    for _ in range(400):
        writes = ctl.tick(bus.reached() if ctl.wants_drive_status() else None)
        bus.apply(writes)
        if ctl.state == State.FAULT:
            break
        clock.t += 0.01
        bus.advance(0.01)
        bus.q[0] = HOME[0]  # joint A held where it started
        ctl.on_encoders(bus.q.copy(), clock())
        worst = max(worst, ctl.move.monitor.deviation_max if ctl.move else 0.0)
    assert ctl.state == State.FAULT and ctl.last_error.code == "TUBE_EXCEEDED", ctl.last_error
    assert writes == [Write("quick_stop_all")] and ctl.move is None
    assert "from the predicted curve" in ctl.last_error.message
    assert worst <= ctl.drives.budget.limit  # every cycle before the stop was within the limit


def test_a_curve_runs_only_in_its_tube_but_from_a_start_without_room():
    """A start with room (its ball of RadiusBudget.room certified): a curve whose tube fails is
    refused, though the curve alone would be certified. A start without room (at ∂A3, where a
    reset must still work): the tube from the first of START_ZONES after the start that
    certifies, said in the notice and the state, else the curve alone."""
    from motion.budget import START_ZONES

    def fake(room: bool, zone_ok: bool):
        def certify(wp, tube=None):
            if tube is None:
                return Cert(True)  # the curve alone
            if len(wp) == 1:  # the start's ball
                return Cert(room, "clearance_not_certifiable (tube)")
            near = np.linalg.norm(wp - HOME, axis=1) < START_ZONES[0]
            return Cert(zone_ok and bool(np.all(tube[near] == 0.0)), "clearance_not_certifiable (tube)")

        return certify

    goal = HOME + np.radians([8.0, 2.0, -1.0])
    for room, zone_ok in ((True, True), (False, True), (False, False)):
        ctl, bus, clock = _tube_controller(fake(room, zone_ok))
        enable(ctl, bus)
        ctl.compile_now(MoveJp(move_id="m", waypoints=[HOME.tolist(), goal.tolist()], strategy="synchronized"))
        if room:
            assert ctl.move is None and ctl.last_error.code == "PATH_NOT_CERTIFIED"
            assert "synchronized: clearance_not_certifiable" in ctl.last_error.message
            continue
        snap = ctl.snapshot()
        assert ctl.move is not None and "the start has no room for a tube" in snap.notice, ctl.last_error
        if zone_ok:
            assert snap.tube_from == START_ZONES[0] and snap.tube_radius > ctl.drives.budget.limit
            assert f"from {math.degrees(START_ZONES[0]):.0f} deg after the start" in snap.notice
        else:
            assert snap.tube_radius == 0.0 and "certified along the curve only" in snap.notice
        run(ctl, bus, clock, 20.0)
        assert ctl.move is None and ctl.state == State.ENABLED, ctl.last_error


def test_the_tube_holds_every_quick_stop_of_the_twin():
    """The braking part of the radius is the twin's own quick stop: from full speed on every
    joint, the twin's drives come to rest within the budget's stopping distance."""
    from drivers.sim.twin import MechanismTwin
    from motion.budget import RadiusBudget
    from planner.geometry import load_geometry

    device = load_device()
    twin = MechanismTwin(load_geometry(), device, HOME.copy())
    budget = RadiusBudget.of(0.0, 0.05, 4096, device.encoders.rate_hz)
    braking_and_growth = budget.segment_radius((LIMITS.ramp_speed_raw,) * 3, (LIMITS.ramp_accel_raw,) * 3, GEAR)
    growth = budget.detection_s * math.sqrt(3) * ramp_limits(LIMITS.ramp_speed_raw, 1, 1, GEAR)[0]
    braking = braking_and_growth - budget.encoder_step - budget.chord - growth
    v = ramp_limits(LIMITS.ramp_speed_raw, 1, 1, GEAR)[0]
    from drivers.sc040b import MODE_QUICK_STOP

    for d in twin.drives:
        d.mode = MODE_QUICK_STOP
    twin.qd[:] = v
    q0 = twin.q.copy()
    for _ in range(2000):
        twin.step(0.0005)
    assert np.all(twin.qd == 0.0)
    q0 = np.clip(q0, twin.geometry.joint_lower, twin.geometry.joint_upper)
    assert np.linalg.norm(twin.q - q0) <= braking * (1 + 1e-6), (np.degrees(twin.q - q0), math.degrees(braking))


def test_the_stop_threads_tube_check_reads_the_controller_and_its_stop_faults_it():
    """What the motor service's stop thread asks at every reading (tube_check: nothing while
    the reading is within the limit, a trip once it is not, changing nothing), and the stop it
    then writes reaching the controller (TubeStop: FAULT TUBE_EXCEEDED; nothing to fault when
    not enabled)."""
    from services.motor_events import TubeStop

    ctl, bus, clock = _tube_controller()
    assert ctl.tube_check() is None and ctl.handle(TubeStop("x")) == []  # no move, not enabled
    enable(ctl, bus)
    goal = HOME + np.radians([6.0, 0.0, 0.0])
    ctl.compile_now(MoveJp(move_id="t", waypoints=[HOME.tolist(), goal.tolist()], strategy="synchronized"))
    bus.apply(ctl.tick())
    assert ctl.tube_check() is None
    ctl.on_encoders(HOME + np.radians([0.0, 0.5, 0.0]), clock())  # half a degree off the curve
    trip = ctl.tube_check()
    assert trip is not None and "0.500 deg from the predicted curve" in trip.message and ctl.state == State.ENABLED
    assert trip.code == "TUBE_EXCEEDED" and ctl.move.monitor.deviation_max < trip.deviation  # only read
    assert ctl.handle(TubeStop(trip.message, deviation=trip.deviation)) == [Write("quick_stop_all")]
    assert ctl.state == State.FAULT and ctl.last_error.code == "TUBE_EXCEEDED" and ctl.move is None


class LateBus(FakeBus):
    """FakeBus whose targets reach each drive `delays[j]` after they were written (the three
    writes follow one another on the bus)."""

    def __init__(self, q: np.ndarray, delays=(0.004, 0.008, 0.012)) -> None:
        super().__init__(q)
        self.delays = delays
        self.t = 0.0
        self.pending: list[tuple[float, int, float]] = []

    def apply(self, writes: list[Write]) -> list:
        out = []
        for w in writes:
            if w.op == "move_to":
                self.writes.append(w)
                self.pending.append((self.t + self.delays[w.joint], w.joint, w.args[0]))
            else:
                out += super().apply([w])
        return out

    def step(self, dt: float) -> None:
        self.t += dt
        for item in [p for p in self.pending if p[0] <= self.t]:
            self.pending.remove(item)
            self.target[item[1]] = item[2]
        for j in range(3):
            lim = ramp_limits(self.speed[j], self.accel[j], self.accel[j], GEAR)
            self.q[j], self.v[j] = ramp_step(self.q[j], self.v[j], self.target[j], *lim, dt)


def test_late_on_the_fly_switches_stay_within_the_limits_of_the_segments_they_enter():
    """`paper` switches when the controller reads the device within tolerance, later than the
    prediction does: readings up to an encoder period old and quantised to a count, control
    cycles of 5-20 ms, targets reaching the drives 4-12 ms after the decision. Moves through
    via points never trip the monitor, whose limit on a segment entered on the fly carries the
    switch's allowance (RadiusBudget.switch_errors); the device file's limit alone would have
    been exceeded (the case the allowance is for), and `synchronized` gets none."""
    from drivers.encoder_protocol import COUNTS_PER_REV

    count = 2 * math.pi / COUNTS_PER_REV
    rng = np.random.default_rng(4)
    worst_excess = 0.0
    for trial in range(12):
        ctl, _, clock = _tube_controller()
        bus = LateBus(HOME)
        ctl.on_encoders(bus.q.copy(), clock())
        enable(ctl, bus)
        wps = [HOME] + [HOME + np.radians(rng.uniform(-12, 12, 3)) for _ in range(3)]
        ctl.compile_now(MoveJp(move_id=f"late{trial}", waypoints=[w.tolist() for w in wps], strategy="paper"))
        mv = ctl.move
        assert mv is not None and mv.strategy == "paper", ctl.last_error
        assert mv.plan.monitor_limits[0] == ctl.drives.budget.limit and np.all(
            mv.plan.monitor_limits[1:] > ctl.drives.budget.limit
        )
        history = [(clock.t, bus.q.copy())]
        for _ in range(3000):  # bounded: 30 s of 10 ms cycles at most
            cycle = rng.uniform(0.005, 0.020)
            for _ in range(max(1, round(cycle / 0.002))):
                bus.step(0.002)
                clock.t += 0.002
                history.append((clock.t, bus.q.copy()))
            age = rng.uniform(0.0, 0.005)
            stamp, q_then = next((t, q) for t, q in reversed(history) if t <= clock.t - age)
            ctl.on_encoders(np.round(q_then / count) * count, stamp)
            assert ctl.tube_check() is None, ctl.tube_check()
            for ev in bus.apply(ctl.tick(bus.reached() if ctl.wants_drive_status() else None)):
                bus.apply(ctl.handle(ev))
            assert ctl.state == State.ENABLED, ctl.last_error
            if ctl.move is None:
                break
        assert ctl.move is None and bus.reached()
        worst_excess = max(worst_excess, mv.monitor.deviation_max - ctl.drives.budget.limit)
    assert worst_excess > 0  # the device file's limit alone would have tripped
    ctl, _ = _tube_controller()[:2]
    ex = plan_execution(HOME, np.array(wps), "synchronized", LIMITS, GEAR, math.radians(0.5), MOTION)
    assert np.all(ctl.drives.budget.switch_errors(ex) == 0.0)


def test_a_target_refused_by_an_estops_latch_leaves_the_estop_as_the_cause():
    """The e-stop thread quick-stops (the bus latches) while the control thread writes a
    target, which the bus refuses (STOP_LATCHED). The e-stop goes first (the motor service
    takes a pending one before the refusal), and the refusal then changes nothing: the
    controller stays FAULT with ESTOP, and no second quick stop is written."""
    ctl, bus, clock = make()
    enable(ctl, bus)
    goal = HOME + np.radians([3.0, -2.0, 1.0])
    bus.apply(ctl.compile_now(MoveJp(move_id="m1", waypoints=[HOME.tolist(), goal.tolist()], strategy="paper")))
    assert ctl.handle(Estop(reason="pedal")) == [Write("quick_stop_all")]
    assert ctl.handle(BusFailure("STOP_LATCHED", "target=803 refused: quick-stopped and not enabled since")) == []
    assert ctl.state == State.FAULT and ctl.last_error.code == "ESTOP" and ctl.last_error.message == "pedal"


def test_the_setpoint_is_the_predicted_curve_at_the_monitors_instant():
    """setpoint_js: while a move runs, the point of its predicted curve at the instant the
    monitor compares a reading with (the segment's clock from its targets); None without one."""
    ctl, bus, clock = _tube_controller()
    enable(ctl, bus)
    assert ctl.setpoint(clock()) is None
    goal = HOME + np.radians([6.0, -4.0, 2.0])
    ctl.compile_now(MoveJp(move_id="sp", waypoints=[HOME.tolist(), goal.tolist()], strategy="synchronized"))
    bus.apply(ctl.tick())
    mv, sent = ctl.move, ctl.move.runner.sent_at
    ex = mv.execution
    move_id, q = ctl.setpoint(sent + 0.4)
    assert move_id == "sp" and np.allclose(q, [np.interp(0.4, ex.t, ex.q[:, j]) for j in range(3)])
    assert np.allclose(ctl.setpoint(sent + 1e3)[1], ex.q[-1])  # held at the segment's end
    run(ctl, bus, clock, 20.0)
    assert ctl.move is None and ctl.setpoint(clock()) is None


def test_a_reading_is_stamped_when_the_board_took_it_not_when_it_came():
    """ReadingClock: readings that arrive in a burst after a stall (the board's frames held
    up on the way) are stamped at the instants the board took them, from its sequence
    numbers; a reading is never stamped after it arrived; a restart (the sequence going
    back, or a jump of more than a second) starts the estimate again."""
    from services.reading_clock import ReadingClock

    clock, period = ReadingClock(0.005), 0.005
    jitter = np.random.default_rng(1).uniform(0.0005, 0.002, 400)
    stamps = [clock.stamp(k, 100.0 + k * period + jitter[k]) for k in range(400)]  # a steady feed
    assert all(s <= 100.0 + k * period + jitter[k] for k, s in enumerate(stamps))
    assert np.allclose(np.diff(stamps[200:]), period, atol=1e-4)  # the board's grid (to 0.1 ms), not the jitter
    # 100 ms with nothing, then the 20 readings taken meanwhile arrive together
    burst = [clock.stamp(k, 100.0 + 420 * period + 0.001) for k in range(400, 420)]
    assert np.allclose(np.diff(burst), period) and burst[0] < 100.0 + 400 * period + 0.003
    # the encoder service restarted: its sequence starts again, the stamp is the arrival
    assert clock.stamp(3, 200.0) == 200.0 and clock.stamp(4, 200.005) <= 200.005


def _compile(ctl, job):
    """What services/move_compiler.py does with a job, here on the test's thread."""
    from services.move_compiler import compile_job

    return compile_job(job, ctl.drives, ctl.certify)


def test_a_move_is_taken_then_started_from_its_compile_and_one_compiles_at_a_time():
    ctl, bus, clock = make()
    enable(ctl, bus)
    goal = HOME + np.radians([3.0, -2.0, 1.0])
    assert ctl.handle(MoveJp(move_id="a", waypoints=[HOME.tolist(), goal.tolist()])) == []
    job = ctl.take_compile()
    assert job is not None and ctl.compiling == "a" and ctl.move is None and ctl.take_compile() is None
    ctl.handle(MoveJp(move_id="b", waypoints=[HOME.tolist(), goal.tolist()]))
    assert ctl.last_error.code == "BUSY" and "being compiled" in ctl.last_error.message and ctl.take_compile() is None
    bus.apply(ctl.handle(_compile(ctl, job)))
    assert ctl.move is not None and ctl.move.move_id == "a" and ctl.compiling is None and ctl.last_error is None


@pytest.mark.parametrize(
    "voiding", [Estop(reason="test"), StateCommand(command="stop"), StateCommand(command="torque_mode")]
)
def test_a_move_voided_while_it_compiles_never_starts(voiding):
    ctl, bus, clock = make()
    enable(ctl, bus)
    goal = HOME + np.radians([3.0, -2.0, 1.0])
    ctl.handle(MoveJp(move_id="v", waypoints=[HOME.tolist(), goal.tolist()]))
    job = ctl.take_compile()
    bus.apply(ctl.handle(voiding))
    state = (ctl.state, ctl.control, ctl.last_error)
    assert (
        ctl.handle(_compile(ctl, job)) == [] and ctl.move is None and (ctl.state, ctl.control, ctl.last_error) == state
    )


def test_a_device_that_moved_while_its_move_compiled_is_refused():
    ctl, bus, clock = make()
    enable(ctl, bus)
    goal = HOME + np.radians([3.0, -2.0, 1.0])
    ctl.handle(MoveJp(move_id="d", waypoints=[HOME.tolist(), goal.tolist()]))
    job = ctl.take_compile()
    ctl.on_encoders(bus.q + np.radians([0.5, 0.0, 0.0]), clock())  # pushed by half a degree meanwhile
    assert ctl.handle(_compile(ctl, job)) == [] and ctl.move is None
    assert ctl.last_error.code == "START_MISMATCH" and ctl.compiling is None
