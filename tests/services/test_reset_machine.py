"""The reset orchestration state machine with a fake clock: events in, actions out, no Zenoh."""

from __future__ import annotations

import numpy as np

from schemas.messages import Certificate, ErrorInfo, OperatingState, PlanReply, ResetRequest
from services.reset_machine import (
    FRESH_WAIT_S,
    MOVE_START_S,
    SETTLE_S,
    AskPlanner,
    EstopSeen,
    MotorsReported,
    Phase,
    PlanAnswered,
    Publish,
    RequestRefused,
    ResetMachine,
    ResetRequested,
    SendMove,
    SendStateCommand,
    Shutdown,
)

HOME = [-0.785, 0.208, -1.778]
START = [-1.246, 0.281, -1.298]


class Clock:
    def __init__(self) -> None:
        self.t = 50.0

    def __call__(self) -> float:
        return self.t


def machine():
    clock = Clock()
    m = ResetMachine(clock, reset_timeout_s=30.0, plan_timeout_s=2.0, wall_clock=clock)
    m.on_encoders(np.array(START), clock())
    return m, clock


def op(state="DISABLED", control="off", move_id=None, busy=False, error=None, tube=None):
    return OperatingState(
        stamp=0.0, state=state, is_busy=busy, control=control, move_id=move_id, last_error=error, tube_deviation=tube
    )


def reply(path):
    cert = Certificate(
        samples=10,
        spacing=0.01,
        min_eta=0.3,
        min_clearance_mm=9.0,
        continuous_clearance_mm=3.0,
        fcl_min_clearance_mm=9.0,
    )
    return PlanReply(
        waypoints=path,
        morphology="direct",
        length=1.0,
        length_linf_sum=1.0,
        search_ms=0.1,
        certify_ms=0.5,
        wall_ms=0.7,
        certificate=cert,
    )


def moving(m, clock, request_id):
    """A reset planned and its move under way (fresh encoders, enabled position control)."""
    m.on_encoders(np.array(START), clock())
    m.handle(MotorsReported(op("ENABLED", "position")))  # the motor service publishes at 20 Hz
    m.handle(ResetRequested(ResetRequest(request_id=request_id)))
    m.handle(PlanAnswered(request_id, 1, reply([START, HOME]), None))
    m.handle(PlanAnswered(request_id, 2, reply([START, HOME]), None))
    m.handle(MotorsReported(op("ENABLED", "position", move_id=request_id, busy=True)))


def phases(actions):
    return [a.status.phase for a in actions if isinstance(a, Publish)]


def only(actions, kind):
    found = [a for a in actions if isinstance(a, kind)]
    assert len(found) == 1, actions
    return found[0]


def test_a_reset_from_disabled_motors_runs_every_phase():
    m, clock = machine()
    m.handle(MotorsReported(op()))
    out = m.handle(ResetRequested(ResetRequest(request_id="r1")))
    assert phases(out) == ["planning"]
    ask = only(out, AskPlanner)
    assert ask.q0 == START and ask.qf is None and ask.attempt == 1
    out = m.handle(PlanAnswered("r1", 1, reply([START, HOME]), None))
    assert only(out, SendStateCommand).command.command == "enable" and m.phase == Phase.ENABLING
    out = m.handle(MotorsReported(op("ENABLED", "position")))
    ask = only(out, AskPlanner)  # planned again from where the device is now
    assert ask.attempt == 2 and m.phase == Phase.REPLANNING
    out = m.handle(PlanAnswered("r1", 1, reply([START, HOME]), None))
    assert out == []  # an answer to the earlier attempt is ignored
    out = m.handle(PlanAnswered("r1", 2, reply([START, HOME]), None))
    assert only(out, SendMove).move.move_id == "r1" and phases(out) == ["moving"]
    m.handle(MotorsReported(op("ENABLED", "position", move_id="r1", busy=True, tube=0.01)))
    m.handle(MotorsReported(op("ENABLED", "position", move_id="r1", busy=True, tube=0.03)))
    m.on_encoders(np.array(HOME), clock())
    assert m.handle(MotorsReported(op("ENABLED", "position", move_id="r1", busy=False))) == []
    assert m.phase == Phase.SETTLING
    clock.t += SETTLE_S + 1e-3
    out = m.tick()
    done = only(out, Publish).status
    assert done.phase == "done" and done.tube_deviation == 0.03 and np.allclose(done.final_error, 0.0)
    assert m.phase == Phase.IDLE and m.busy is None


def test_torque_mode_is_restored_and_enabled_position_skips_the_mode_change():
    m, clock = machine()
    m.handle(MotorsReported(op("ENABLED", "torque")))
    m.handle(ResetRequested(ResetRequest(request_id="t")))
    out = m.handle(PlanAnswered("t", 1, reply([START, HOME]), None))
    assert only(out, SendStateCommand).command.command == "position_mode"
    out = m.handle(MotorsReported(op("ENABLED", "position")))
    m.handle(PlanAnswered("t", 2, reply([START, HOME]), None))
    m.handle(MotorsReported(op("ENABLED", "position", move_id="t", busy=False)))
    clock.t += SETTLE_S + 1e-3
    out = m.tick()
    assert only(out, SendStateCommand).command.command == "torque_mode" and phases(out) == ["done"]
    # Already ENABLED in position control (a while after that restore): no mode command at all,
    # straight to the re-plan.
    clock.t += 1.0
    m.on_encoders(np.array(START), clock())
    m.handle(MotorsReported(op("ENABLED", "position")))
    m.handle(ResetRequested(ResetRequest(request_id="p")))
    out = m.handle(PlanAnswered("p", 1, reply([START, HOME]), None))
    assert not [a for a in out if isinstance(a, SendStateCommand)] and only(out, AskPlanner).attempt == 2


def test_second_reset_is_busy_and_invalid_requests_fail_visibly():
    m, clock = machine()
    m.handle(ResetRequested(ResetRequest(request_id="a")))
    out = m.handle(ResetRequested(ResetRequest(request_id="b")))
    st = only(out, Publish).status
    assert st.request_id == "b" and st.phase == "failed" and st.error.code == "BUSY" and m.busy == "a"
    st = only(m.handle(RequestRefused("INVALID_REQUEST", "bad")), Publish).status
    assert st.request_id == "invalid" and st.error.code == "INVALID_REQUEST" and m.busy == "a"
    st = only(m.handle(RequestRefused("INVALID_REQUEST", "bad", "own-id")), Publish).status
    assert st.request_id == "own-id" and m.busy == "a"


def test_stale_state_planner_errors_and_silent_planners_fail_the_reset():
    m, clock = machine()
    clock.t += 1.0  # the only reading is old now
    out = m.handle(ResetRequested(ResetRequest(request_id="s")))
    assert phases(out) == ["planning"] and not [a for a in out if isinstance(a, AskPlanner)]
    clock.t += FRESH_WAIT_S + 0.01
    st = only(m.tick(), Publish).status
    assert st.phase == "failed" and st.error.code == "STALE_STATE"

    m.on_encoders(np.array(START), clock())
    m.handle(ResetRequested(ResetRequest(request_id="n")))
    out = m.handle(PlanAnswered("n", 1, None, ErrorInfo("START_OUTSIDE_ASPECT", "not in A3")))
    assert only(out, Publish).status.error.code == "START_OUTSIDE_ASPECT"

    m.on_encoders(np.array(START), clock())
    m.handle(ResetRequested(ResetRequest(request_id="q")))
    clock.t += 6.0
    assert only(m.tick(), Publish).status.error.code == "NO_PLANNER"


def test_motors_that_never_start_or_fault_mid_move_fail_the_reset():
    m, clock = machine()
    m.handle(MotorsReported(op("ENABLED", "position")))
    m.handle(ResetRequested(ResetRequest(request_id="m")))
    m.handle(PlanAnswered("m", 1, reply([START, HOME]), None))
    m.handle(PlanAnswered("m", 2, reply([START, HOME]), None))
    m.handle(MotorsReported(op("ENABLED", "position", error=ErrorInfo("PATH_NOT_CERTIFIED", "refused"))))
    clock.t += MOVE_START_S + 0.1
    st = only(m.tick(), Publish).status
    assert st.phase == "failed" and st.error.code == "PATH_NOT_CERTIFIED"

    moving(m, clock, "f")
    out = m.handle(MotorsReported(op("FAULT", "position", move_id="f", error=ErrorInfo("STALE_STATE", "stale"))))
    st = only(out, Publish).status
    assert st.phase == "failed" and st.error.code == "STALE_STATE" and st.path == [START, HOME]

    # An e-stop's fault can reach the orchestrator before the e-stop itself: an abort all the
    # same, and its hold-off starts then.
    moving(m, clock, "g")
    out = m.handle(MotorsReported(op("FAULT", "position", move_id="g", error=ErrorInfo("ESTOP", "pedal"))))
    st = only(out, Publish).status
    assert st.phase == "aborted" and st.error.code == "ESTOP" and m.busy is None
    m.handle(MotorsReported(op("ENABLED", "position")))
    st = only(m.handle(ResetRequested(ResetRequest(request_id="h"))), Publish).status
    assert st.phase == "failed" and st.error.code == "ESTOP_HOLDOFF"


def test_estop_aborts_and_a_timeout_stops_the_motors():
    m, clock = machine()
    m.handle(MotorsReported(op("ENABLED", "position")))
    m.handle(ResetRequested(ResetRequest(request_id="e")))
    st = only(m.handle(EstopSeen()), Publish).status
    assert st.phase == "aborted" and st.error.code == "ESTOP" and m.busy is None
    assert m.handle(EstopSeen()) == []  # nothing running: nothing to report

    clock.t += 1.1  # past the e-stop hold-off
    moving(m, clock, "slow")
    clock.t += 31.0
    out = m.tick()
    assert only(out, SendStateCommand).command.command == "stop" and only(out, Publish).status.error.code == "TIMEOUT"

    m.on_encoders(np.array(START), clock())
    m.handle(ResetRequested(ResetRequest(request_id="bye")))
    assert only(m.handle(Shutdown()), Publish).status.error.code == "SHUTDOWN"


def test_a_motor_state_not_heard_lately_is_not_believed():
    """After a router restart the last state heard may predate it: ENABLED then means
    nothing, and the reset enables the drives again (harmless) instead of sending a move
    a disabled motor service refuses."""
    from services.reset_machine import OP_FRESH_S, SendStateCommand

    m, clock = machine()
    m.handle(MotorsReported(op("ENABLED", "position")))
    clock.t += OP_FRESH_S + 0.1
    m.on_encoders(np.array(START), clock())
    m.handle(ResetRequested(ResetRequest(request_id="s")))
    out = m.handle(PlanAnswered("s", 1, reply([START, HOME]), None))
    assert only(out, SendStateCommand).command.command == "enable"


def test_resets_arriving_just_after_an_estop_are_refused():
    """E-stops overtake other messages (real-time priority): a reset that arrives within the
    hold-off after one may have been asked before it and must not start."""
    from services.reset_machine import ESTOP_HOLDOFF_S

    m, clock = machine()
    m.handle(MotorsReported(op("ENABLED", "position")))
    m.handle(EstopSeen())
    st = only(m.handle(ResetRequested(ResetRequest(request_id="h"))), Publish).status
    assert st.phase == "failed" and st.error.code == "ESTOP_HOLDOFF"
    clock.t += ESTOP_HOLDOFF_S + 0.01
    m.on_encoders(np.array(START), clock())
    m.handle(MotorsReported(op("ENABLED", "position")))
    out = m.handle(ResetRequested(ResetRequest(request_id="h2")))
    assert only(out, Publish).status.phase == "planning"


def test_a_move_stopped_for_leaving_its_tube_aborts_the_reset():
    m, clock = machine()
    moving(m, clock, "tube")
    err = ErrorInfo("TUBE_EXCEEDED", "the measured state is 0.3 deg from the predicted curve")
    st = only(m.handle(MotorsReported(op("FAULT", "position", move_id="tube", error=err))), Publish).status
    assert st.phase == "aborted" and st.error.code == "TUBE_EXCEEDED" and m.busy is None
    clock.t += 0.1
    moving(m, clock, "next")  # no hold-off: the next reset is taken at once
    assert m.busy is not None


def test_a_reset_right_after_one_that_restored_torque_mode_switches_to_position_first():
    """The torque mode a reset restores at its end is what the motors will say: a reset asked
    before their next state message must not take them for position control (it would send
    its move to drives in torque mode: INVALID_STATE)."""
    m, clock = machine()
    m.handle(MotorsReported(op("ENABLED", "torque")))
    m.handle(ResetRequested(ResetRequest(request_id="t")))
    m.handle(PlanAnswered("t", 1, reply([START, HOME]), None))
    m.handle(MotorsReported(op("ENABLED", "position")))
    m.handle(PlanAnswered("t", 2, reply([START, HOME]), None))
    m.handle(MotorsReported(op("ENABLED", "position", move_id="t", busy=False)))
    clock.t += SETTLE_S + 1e-3
    assert only(m.tick(), SendStateCommand).command.command == "torque_mode"
    m.handle(ResetRequested(ResetRequest(request_id="next")))  # before the motors' next state message
    out = m.handle(PlanAnswered("next", 1, reply([START, HOME]), None))
    assert only(out, SendStateCommand).command.command == "position_mode" and not [
        a for a in out if isinstance(a, SendMove)
    ]


def test_a_move_handed_back_to_a_hand_aborts_the_reset_and_the_next_starts_from_torque_control():
    m, clock = machine()
    moving(m, clock, "pushed")
    err = ErrorInfo("INTERFERENCE", "the measured state is 0.3 deg from the predicted curve: handed back")
    st = only(m.handle(MotorsReported(op("ENABLED", "torque", move_id=None, error=err))), Publish).status
    assert st.phase == "aborted" and st.error.code == "INTERFERENCE" and m.busy is None
    m.handle(ResetRequested(ResetRequest(request_id="after")))
    out = m.handle(PlanAnswered("after", 1, reply([START, HOME]), None))
    assert only(out, SendStateCommand).command.command == "position_mode"


def test_a_move_handed_back_before_the_orchestrator_saw_it_run_still_aborts_the_reset():
    """A hand that pushes as the move starts: the motors' first state after the move_jp already
    names it handed back (not busy, INTERFERENCE). The reset ends aborted at once, not after
    the phase's timeout."""
    m, clock = machine()
    m.on_encoders(np.array(START), clock())
    m.handle(MotorsReported(op("ENABLED", "position")))
    m.handle(ResetRequested(ResetRequest(request_id="quick")))
    m.handle(PlanAnswered("quick", 1, reply([START, HOME]), None))
    m.handle(PlanAnswered("quick", 2, reply([START, HOME]), None))
    assert m.phase == Phase.STARTING
    err = ErrorInfo("INTERFERENCE", "handed back")
    st = only(m.handle(MotorsReported(op("ENABLED", "torque", move_id="quick", error=err))), Publish).status
    assert st.phase == "aborted" and st.error.code == "INTERFERENCE"
