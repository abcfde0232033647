"""Planning service and the reset orchestration.

- Queryable planner/plan: PlanRequestMsg -> PlanReply or ErrorReply, in the request's
  encoding (MessagePack, or JSON when asked in JSON). q0 defaults to the latest measured
  state, qf to Q_C.
- On a put to reset: take the latest encoder state, plan to Q_C (or the PTP target), switch
  the motors to position mode, send the certified path, follow the motor service's progress,
  publish reset/status phases (planning, moving, then done / failed / aborted), and restore
  the previous control mode. A second reset while one runs is answered BUSY; every failure
  is published, none is silent.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import zenoh

from planner.api import Planner, PlanRequest
from planner.aspect import load_or_build
from planner.geometry import load_geometry
from planner.validity import ValidityChecker
from schemas.messages import (
    JSON,
    MSGPACK,
    Certificate,
    EncodersMeasuredJs,
    ErrorInfo,
    Estop,
    MoveJp,
    OperatingState,
    PlanReply,
    PlanRequestMsg,
    ResetRequest,
    ResetStatus,
    SchemaError,
    StateCommand,
    decode,
    encode,
    error_reply,
    mime_of,
)
from services.common import Keys, StackConfig, service_main

STALE_S = 0.25
FRESH_WAIT_S = 1.5
MOVE_START_S = 10.0  # the motor service certifies the path before it starts


def plan_reply(res) -> PlanReply:
    c = res.certificate
    return PlanReply(
        waypoints=res.waypoints.tolist(),
        morphology=res.morphology,
        length=res.length_l2,
        length_linf_sum=res.length_linf_sum,
        search_ms=res.search_ms,
        certify_ms=res.certify_ms,
        wall_ms=res.wall_ms,
        certificate=Certificate(
            samples=c.samples,
            spacing=math.radians(c.spacing_deg),
            min_eta=c.min_eta,
            min_clearance_mm=c.min_clearance_mm,
            continuous_clearance_mm=c.continuous_clearance_mm,
            fcl_min_clearance_mm=c.fcl_min_clearance_mm,
        ),
    )


class Orchestrator:
    """Shared state between the Zenoh callbacks and the reset worker."""

    def __init__(self, planner: Planner) -> None:
        self.planner = planner
        self.lock = threading.Lock()
        self.q: np.ndarray | None = None
        self.q_stamp = 0.0
        self.op: OperatingState | None = None
        self.op_event = threading.Condition(self.lock)
        self.busy: str | None = None
        self.abort = threading.Event()

    def latest_q(self, wait_s: float = 0.0) -> np.ndarray | None:
        """The latest joint reading if fresh; waits up to wait_s for one (a sensor session
        that just reconnected needs a moment)."""
        end = time.monotonic() + wait_s
        while True:
            with self.lock:
                if self.q is not None and time.monotonic() - self.q_stamp <= STALE_S:
                    return self.q.copy()
            if time.monotonic() >= end:
                return None
            time.sleep(0.02)


def serve(cfg: StackConfig):
    geometry = load_geometry(cfg.geometry or None)
    checker = ValidityChecker(geometry)
    aspect, _ = load_or_build(checker)
    planner = Planner(checker, aspect)
    planner.warm_up()
    keys = Keys(cfg.dev)

    def loop(session: zenoh.Session, stop: threading.Event) -> None:
        orch = Orchestrator(planner)
        pub_status = session.declare_publisher(keys.reset_status, encoding=MSGPACK)

        def status(rid: str, phase: str, **kw) -> None:
            pub_status.put(encode(ResetStatus(request_id=rid, phase=phase, stamp=time.time(), **kw)))

        def send(key: str, msg) -> None:
            session.put(key, encode(msg), encoding=MSGPACK)

        def on_encoders(sample: zenoh.Sample) -> None:
            try:
                msg = decode(sample.payload.to_bytes(), EncodersMeasuredJs, mime_of(sample.encoding))
            except SchemaError:
                return
            with orch.lock:
                orch.q, orch.q_stamp = np.asarray(msg.q), time.monotonic()

        def on_state(sample: zenoh.Sample) -> None:
            try:
                msg = decode(sample.payload.to_bytes(), OperatingState, mime_of(sample.encoding))
            except SchemaError:
                return
            with orch.op_event:
                orch.op = msg
                orch.op_event.notify_all()

        def wait_state(pred, timeout: float) -> OperatingState | None:
            end = time.monotonic() + timeout
            with orch.op_event:
                while True:
                    if orch.op is not None and pred(orch.op):
                        return orch.op
                    left = end - time.monotonic()
                    if left <= 0 or orch.abort.is_set() or stop.is_set():
                        return None
                    orch.op_event.wait(min(left, 0.05))

        def run_reset(req: ResetRequest) -> None:
            rid = req.request_id
            t0 = time.monotonic()
            try:
                status(rid, "planning", strategy=req.strategy)
                q0 = orch.latest_q(wait_s=FRESH_WAIT_S)
                if q0 is None:
                    return status(rid, "failed", error=ErrorInfo("STALE_STATE", "no fresh encoder data"))
                qf = None if req.target is None else np.asarray(req.target)
                res = planner.plan(PlanRequest(q0, qf, timeout=2.0))
                if not res.ok:
                    return status(rid, "failed", error=ErrorInfo(res.error.code, res.error.message))
                path = res.waypoints.tolist()
                with orch.lock:
                    previous = orch.op.control if orch.op is not None else "off"
                    was = orch.op.state if orch.op is not None else "DISABLED"
                # Mode changes only when needed, each confirmed by the state it produces before
                # anything else is sent (commands on different keys are not ordered).
                if was != "ENABLED":
                    send(keys.state_command, StateCommand(command="enable"))  # enables in position control
                    if wait_state(lambda s: s.state == "ENABLED" and s.control == "position", 3.0) is None:
                        return status(rid, "failed", error=ErrorInfo("MOTORS", "the motors did not enable"), path=path)
                elif previous != "position":
                    send(keys.state_command, StateCommand(command="position_mode"))
                    if wait_state(lambda s: s.control == "position" and s.state == "ENABLED", 3.0) is None:
                        return status(rid, "failed", error=ErrorInfo("MOTORS", "no position mode"), path=path)
                # Re-plan from where the device is now (switching modes may have moved it a hair).
                q0 = orch.latest_q(wait_s=FRESH_WAIT_S)
                if q0 is None:
                    return status(rid, "failed", error=ErrorInfo("STALE_STATE", "no fresh encoder data"), path=path)
                res = planner.plan(PlanRequest(q0, qf, timeout=2.0))
                if not res.ok:
                    return status(rid, "failed", error=ErrorInfo(res.error.code, res.error.message))
                path = res.waypoints.tolist()
                send(keys.move_jp, MoveJp(move_id=rid, waypoints=path, strategy=req.strategy))
                status(rid, "moving", path=path, morphology=res.morphology, strategy=req.strategy)
                # Started once the motor service shows this move, busy or (a short one) already done.
                started = wait_state(lambda s: s.move_id == rid, MOVE_START_S)
                if started is None:
                    err = (
                        orch.op.last_error
                        if orch.op is not None and orch.op.last_error
                        else ErrorInfo("MOTORS", "move not started")
                    )
                    return status(rid, "aborted" if orch.abort.is_set() else "failed", error=err, path=path)
                tube = 0.0

                def finished(s: OperatingState) -> bool:
                    nonlocal tube
                    if s.tube_deviation is not None:
                        tube = max(tube, s.tube_deviation)
                    return s.move_id == rid and not s.is_busy or s.state in ("FAULT", "PAUSED", "DISABLED")

                end = wait_state(finished, cfg.reset_timeout_s)
                if orch.abort.is_set():
                    return status(rid, "aborted", error=ErrorInfo("ESTOP", "reset aborted"), path=path)
                if end is None:
                    send(keys.state_command, StateCommand(command="stop"))
                    return status(rid, "failed", error=ErrorInfo("TIMEOUT", f"not done in {cfg.reset_timeout_s} s"), path=path)
                if end.state != "ENABLED":
                    err = end.last_error or ErrorInfo("MOTORS", f"motors went {end.state}")
                    return status(rid, "failed", error=err, path=path)
                time.sleep(0.05)
                q_end = orch.latest_q()
                target = np.asarray(path[-1])
                if previous == "torque":
                    send(keys.state_command, StateCommand(command="torque_mode"))
                status(
                    rid,
                    "done",
                    path=path,
                    morphology=res.morphology,
                    strategy=req.strategy,
                    duration_s=time.monotonic() - t0,
                    final_error=None if q_end is None else (q_end - target).tolist(),
                    tube_deviation=tube,
                )
            except Exception as exc:  # a bug must still end the reset visibly
                status(rid, "failed", error=ErrorInfo("INTERNAL", f"{type(exc).__name__}: {exc}"))
            finally:
                with orch.lock:
                    orch.busy = None

        def on_reset(sample: zenoh.Sample) -> None:
            try:
                req = decode(sample.payload.to_bytes(), ResetRequest, mime_of(sample.encoding))
            except SchemaError as exc:
                return status("invalid", "failed", error=ErrorInfo(exc.code, exc.message))
            with orch.lock:
                if orch.busy is not None:
                    busy = orch.busy
                else:
                    busy = None
                    orch.busy = req.request_id
                    orch.abort.clear()
            if busy is not None:
                return status(req.request_id, "failed", error=ErrorInfo("BUSY", f"reset {busy} is running"))
            threading.Thread(target=run_reset, args=(req,), daemon=True, name=f"reset-{req.request_id}").start()

        def on_estop(sample: zenoh.Sample) -> None:
            try:
                decode(sample.payload.to_bytes(), Estop, mime_of(sample.encoding))
            except SchemaError:
                pass  # an e-stop is honoured even when malformed
            orch.abort.set()

        def on_plan(query: zenoh.Query) -> None:
            mime = mime_of(query.encoding) if query.payload is not None else MSGPACK
            reply_mime = JSON if mime == JSON else MSGPACK
            try:
                req = decode(query.payload.to_bytes() if query.payload is not None else b"\x80", PlanRequestMsg, mime)
                q0 = np.asarray(req.q0) if req.q0 is not None else orch.latest_q()
                if q0 is None:
                    out = error_reply("STALE_STATE", "no q0 given and no fresh encoder data")
                else:
                    qf = None if req.qf is None else np.asarray(req.qf)
                    res = planner.plan(PlanRequest(q0, qf, planner=req.planner, metric=req.metric, timeout=req.timeout))
                    out = plan_reply(res) if res.ok else error_reply(res.error.code, res.error.message)
            except SchemaError as exc:
                out = error_reply(exc.code, exc.message)
            query.reply(query.key_expr, encode(out, reply_mime), encoding=reply_mime)

        subs = [
            session.declare_subscriber(keys.encoders_js, on_encoders),
            session.declare_subscriber(keys.operating_state, on_state),
            session.declare_subscriber(keys.reset, on_reset),
            session.declare_subscriber(keys.estop, on_estop),
        ]
        qable = session.declare_queryable(keys.plan, on_plan)
        try:
            stop.wait()
        finally:
            orch.abort.set()
            qable.undeclare()
            for s in subs:
                s.undeclare()

    return loop


def main(argv: list[str] | None = None) -> None:
    service_main("planner", __doc__.splitlines()[0], lambda cfg, _args: serve(cfg), argv)


if __name__ == "__main__":
    main()
