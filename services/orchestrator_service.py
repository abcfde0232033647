"""Reset orchestrator: runs one device's resets (services/reset_machine.py) over Zenoh.

Exactly one orchestrator owns a device's resets. It listens to `reset`, `estop`, the encoder
feed and the motors' operating state, asks any planner replica over `planner/plan` like a
remote client, commands the motor service (`state_command`, `move_jp`) and publishes
`reset/status`. The Zenoh callbacks only decode and queue events; one thread runs the
machine, so its transitions never interleave.
"""

from __future__ import annotations

import queue
import threading
import time

import numpy as np
import zenoh

from schemas.messages import (
    MSGPACK,
    EncodersMeasuredJs,
    ErrorInfo,
    Estop,
    OperatingState,
    PlanReply,
    PlanRequestMsg,
    ResetRequest,
    SchemaError,
    decode,
    encode,
    mime_of,
)
from services import client
from services.config import StackConfig
from services.keys import Keys
from services.log import EventLog
from services.reset_machine import (
    EstopSeen,
    MotorsReported,
    PlanAnswered,
    Publish,
    RequestPlan,
    RequestRefused,
    ResetMachine,
    ResetRequested,
    SendMove,
    SendStateCommand,
    Shutdown,
)
from services.runtime import service_main

TICK_S = 0.02
QUEUE_MAX = 256  # events waiting for the machine; reset floods beyond it are dropped and counted


def serve(cfg: StackConfig, log: EventLog):
    keys = Keys(cfg.dev)

    def loop(session: zenoh.Session, stop: threading.Event) -> None:
        machine = ResetMachine(time.monotonic, cfg.reset_timeout_s, cfg.plan_timeout_s)
        events: queue.Queue = queue.Queue(maxsize=QUEUE_MAX)
        estop = threading.Event()  # never queued behind anything
        dropped = [0]
        pub_status = session.declare_publisher(keys.reset_status, encoding=MSGPACK)

        def offer(ev) -> None:
            try:
                events.put_nowait(ev)
            except queue.Full:
                dropped[0] += 1
                log("dropped", event=type(ev).__name__, dropped_total=dropped[0])

        def on_encoders(sample: zenoh.Sample) -> None:
            try:
                msg = decode(sample.payload.to_bytes(), EncodersMeasuredJs, mime_of(sample.encoding))
            except SchemaError:
                return
            machine.on_encoders(np.asarray(msg.q), time.monotonic())

        def on_state(sample: zenoh.Sample) -> None:
            try:
                offer(MotorsReported(decode(sample.payload.to_bytes(), OperatingState, mime_of(sample.encoding))))
            except SchemaError:
                return

        def on_reset(sample: zenoh.Sample) -> None:
            try:
                req = decode(sample.payload.to_bytes(), ResetRequest, mime_of(sample.encoding))
            except SchemaError as exc:
                log("refused", key=keys.reset, code=exc.code, message=exc.message)
                return offer(RequestRefused(exc.code, exc.message))
            log("reset_requested", request_id=req.request_id, strategy=req.strategy, target=req.target)
            offer(ResetRequested(req))

        def on_estop(sample: zenoh.Sample) -> None:
            try:
                msg = decode(sample.payload.to_bytes(), Estop, mime_of(sample.encoding))
                reason = msg.reason
            except SchemaError as exc:
                reason = f"malformed e-stop honoured ({exc.message})"  # an e-stop counts, whatever its payload
            log("estop", reason=reason)
            estop.set()

        def ask(action: RequestPlan) -> None:
            req = PlanRequestMsg(q0=action.q0, qf=action.qf, timeout=action.timeout)
            try:
                got = client.plan(session, keys, req)
            except Exception as exc:  # a session error must still end the reset visibly
                got = ErrorInfo("INTERNAL", f"{type(exc).__name__}: {exc}")
            ok = isinstance(got, PlanReply)
            offer(PlanAnswered(action.request_id, action.attempt, got if ok else None, None if ok else got))

        def carry_out(actions) -> None:
            for a in actions:
                if isinstance(a, Publish):
                    st = a.status
                    pub_status.put(encode(st))
                    log("reset_" + st.phase, request_id=st.request_id, morphology=st.morphology,
                        error=None if st.error is None else st.error.code, duration_s=st.duration_s)  # fmt: skip
                elif isinstance(a, SendStateCommand):
                    session.put(keys.state_command, encode(a.command), encoding=MSGPACK)
                    log("state_command", command=a.command.command)
                elif isinstance(a, SendMove):
                    session.put(keys.move_jp, encode(a.move), encoding=MSGPACK)
                    log("move_sent", move_id=a.move.move_id, waypoints=len(a.move.waypoints), strategy=a.move.strategy)
                elif isinstance(a, RequestPlan):
                    threading.Thread(target=ask, args=(a,), daemon=True, name=f"plan-{a.request_id}").start()

        subs = [
            session.declare_subscriber(keys.encoders_js, on_encoders),
            session.declare_subscriber(keys.operating_state, on_state),
            session.declare_subscriber(keys.reset, on_reset),
            session.declare_subscriber(keys.estop, on_estop),
        ]
        try:
            while not stop.is_set():
                if estop.is_set():
                    estop.clear()
                    carry_out(machine.handle(EstopSeen()))
                try:
                    carry_out(machine.handle(events.get(timeout=TICK_S)))
                except queue.Empty:
                    pass
                carry_out(machine.tick())
        finally:
            for s in subs:
                s.undeclare()
            carry_out(machine.handle(Shutdown()))  # a running reset is followed by nobody now: say so
            pub_status.undeclare()

    return loop


def main(argv: list[str] | None = None) -> int:
    return service_main("orchestrator", __doc__.splitlines()[0], lambda cfg, _args, log: serve(cfg, log), argv)


if __name__ == "__main__":
    raise SystemExit(main())
