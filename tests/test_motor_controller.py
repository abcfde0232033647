"""The motor controller state machine with a fake bus and a fake clock: every transition in
milliseconds, no Zenoh, no drives."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from drivers.config import load_device
from drivers.simplex import table_a3_limits
from schemas.messages import Estop, MoveJp, ServoJf, StateCommand
from services.motor_controller import BusFailure, MotorController, QuickStopReport, Refused, State, Write

HOME = np.radians([-45.0, 11.9, -101.9])
LIMITS = table_a3_limits(load_device().motors)
SPEED = math.radians(6.9)  # rad/s at full ramp speed (joint side)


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
    """Joints that run at a speed proportional to their ramp register toward their target;
    quick stop freezes them. Records every write; drives listed in `silent` do not answer."""

    def __init__(self, q: np.ndarray) -> None:
        self.q = q.astype(float).copy()
        self.target = self.q.copy()
        self.speed = np.full(3, float(LIMITS.ramp_speed_raw))
        self.writes: list[Write] = []
        self.silent: set[int] = set()

    def apply(self, writes: list[Write]) -> list:
        """As the motor service's executor does: in order, failures become events."""
        for w in writes:
            self.writes.append(w)
            if w.op == "quick_stop_all":
                self.target = self.q.copy()
                if self.silent:
                    return [QuickStopReport(len(self.silent))]
            elif w.op == "ramp":
                self.speed[w.joint] = w.args[0]
            elif w.op == "move_to":
                if w.joint in self.silent:
                    return [BusFailure("NO_ANSWER", f"slave {w.joint + 1} did not answer")]
                self.target[w.joint] = w.args[0]
        return []

    def advance(self, dt: float) -> None:
        step = SPEED * self.speed / LIMITS.ramp_speed_raw * dt
        self.q += np.clip(self.target - self.q, -step, step)

    def reached(self) -> bool:
        return bool(np.allclose(self.q, self.target, atol=1e-9))


def make(certified=True, q=HOME):
    clock = FakeClock()
    bus = FakeBus(q)
    ctl = MotorController(LIMITS, lambda wp: Cert(certified, None if certified else "self_collision"), 0.1, clock)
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
    assert bus.apply(ctl.handle(MoveJp(move_id="m1", waypoints=[HOME.tolist(), goal.tolist()], strategy="paper"))) == []
    assert ctl.move is not None and ctl.snapshot().is_busy
    run(ctl, bus, clock, 5.0)
    assert ctl.move is None and np.allclose(bus.q, goal)
    snap = ctl.snapshot()
    assert snap.move_id == "m1" and not snap.is_busy and snap.move_progress == 1.0 and snap.state == "ENABLED"


def test_synchronized_scales_every_ramp_by_the_joints_share():
    ctl, bus, clock = make()
    enable(ctl, bus)
    goal = HOME + np.radians([4.0, -2.0, 1.0])
    ctl.handle(MoveJp(move_id="s", waypoints=[HOME.tolist(), goal.tolist()], strategy="synchronized"))
    writes = ctl.tick()
    ramps = {w.joint: w.args for w in writes if w.op == "ramp"}
    assert ramps[0][0] == LIMITS.ramp_speed_raw
    assert ramps[1][0] == int(LIMITS.ramp_speed_raw * 0.5) and ramps[2][0] == int(LIMITS.ramp_speed_raw * 0.25)
    assert [w.args[0] for w in writes if w.op == "move_to"] == pytest.approx(goal.tolist())


def test_refused_moves_leave_the_drives_alone():
    ctl, bus, clock = make(certified=False)
    path = [HOME.tolist(), (HOME + 0.05).tolist()]
    assert ctl.handle(MoveJp(move_id="x", waypoints=path)) == []
    assert ctl.last_error.code == "INVALID_STATE"  # not enabled yet
    enable(ctl, bus)
    assert ctl.handle(MoveJp(move_id="x", waypoints=path)) == []
    assert ctl.last_error.code == "PATH_NOT_CERTIFIED" and ctl.move is None
    far = [(HOME + math.radians(2.0)).tolist(), HOME.tolist()]
    assert ctl.handle(MoveJp(move_id="y", waypoints=far)) == []
    assert ctl.last_error.code == "START_MISMATCH"
    assert ctl.handle(ServoJf(effort=[0.0, 0.0, 0.0])) == [] and ctl.last_error.code == "INVALID_STATE"
    assert not [w for w in bus.writes if w.op in ("move_to", "set_torque")]


def test_stale_encoder_data_mid_move_quick_stops_and_faults():
    ctl, bus, clock = make()
    enable(ctl, bus)
    ctl.handle(MoveJp(move_id="m", waypoints=[HOME.tolist(), (HOME + math.radians(5)).tolist()]))
    bus.apply(ctl.tick())
    clock.t += 0.11  # no reading for longer than the watchdog
    writes = ctl.tick()
    assert writes == [Write("quick_stop_all")]
    assert ctl.state == State.FAULT and ctl.last_error.code == "STALE_STATE" and ctl.move is None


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
    # Only an explicit enable leaves FAULT.
    assert ctl.handle(StateCommand(command="position_mode")) == [] and ctl.state == State.FAULT
    enable(ctl, bus)


def test_a_drive_that_stops_answering_faults_the_controller():
    ctl, bus, clock = make()
    enable(ctl, bus)
    bus.silent = {1}
    ctl.handle(MoveJp(move_id="m", waypoints=[HOME.tolist(), (HOME + math.radians(2)).tolist()]))
    events = bus.apply(ctl.tick())
    assert events and isinstance(events[0], BusFailure)
    assert bus.apply(ctl.handle(events[0])) == [QuickStopReport(1)]
    assert ctl.state == State.FAULT and ctl.last_error.code == "NO_ANSWER" and ctl.move is None


def test_mode_commands_are_idempotent_and_torque_needs_torque_mode():
    ctl, bus, clock = make()
    enable(ctl, bus)
    ctl.handle(MoveJp(move_id="m", waypoints=[HOME.tolist(), (HOME + math.radians(2)).tolist()]))
    assert ctl.handle(StateCommand(command="position_mode")) == [] and ctl.move is not None  # no abort
    writes = ctl.handle(StateCommand(command="torque_mode"))
    assert ctl.control == "torque" and ctl.move is None and Write("enable_torque", 0) in writes
    assert ctl.handle(ServoJf(effort=[0.1, 0.0, -0.1])) == [Write("set_torque", j, (e,)) for j, e in enumerate([0.1, 0.0, -0.1])]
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
