"""Reset orchestrator: runs one device's resets (services/reset_machine.py) over Zenoh.

Exactly one orchestrator owns a device's resets: several may run (a standby, or a scaled
service by mistake), and the one that leads (services/leadership.py, by liveliness under
`orchestrator/candidates`) takes the reset requests; the others log them and wait. It
listens to `reset`, `estop`, the encoder feed and the motors' operating state, asks a
planner replica over `planner/plan` like a remote client, commands the motor service
(`state_command`, `move_jp`) and publishes `reset/status`. The Zenoh callbacks only decode
and queue events; one thread runs the machine, so its transitions never interleave.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable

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
    ResetStatus,
    SchemaError,
    decode,
    encode,
    mime_of,
    request_id_of,
)
from services import client
from services.admission import Admission, source_of
from services.config import StackConfig
from services.keys import Keys
from services.leadership import Leadership
from services.log import EventLog, Throttle
from services.reset_machine import (
    AskPlanner,
    EstopSeen,
    MotorsReported,
    PlanAnswered,
    Publish,
    RequestRefused,
    ResetMachine,
    ResetRequested,
    SendMove,
    SendStateCommand,
    Shutdown,
)
from services.runtime import drain, serve_node, service_main

TICK_S = 0.02
QUEUE_MAX = 256  # events waiting for the machine; reset floods beyond it are dropped and counted
# The refusals a burst of admitted requests gets: published up to BUSY_STATUS_PER_S, then counted.
FLOOD_ANSWERS = ("BUSY", "ESTOP_HOLDOFF")
# BUSY answers published per second; beyond it counted (reset_busy log). Above what admission
# lets through from every client together (services/admission.py: TOTAL_BURST at once,
# TOTAL_RATE_PER_S after), so every admitted request that is refused is answered.
BUSY_STATUS_PER_S = 500
REQUESTS_LOGGED_PER_S = 50  # reset requests logged one by one per second; the rest are counted


class OrchestratorNode:
    """The orchestrator's I/O around one ResetMachine. Callbacks decode and queue events (an
    e-stop sets a flag that is never queued behind anything); `cycle` runs the machine."""

    def __init__(self, cfg: StackConfig, session: zenoh.Session, log: EventLog) -> None:
        self.session, self.log = session, log
        self.keys = k = Keys(cfg.dev)
        self.machine = ResetMachine(time.monotonic, cfg.reset_timeout_s, cfg.plan_timeout_s)
        self.events: queue.Queue = queue.Queue(maxsize=QUEUE_MAX)
        self.estop = threading.Event()
        self.dropped = 0
        self.busy = 0  # reset requests answered BUSY
        self.holdoff = 0  # reset requests refused in the hold-off after an e-stop
        self.busy_published = Throttle(BUSY_STATUS_PER_S)  # beyond it, BUSY answers are counted, not published
        self.requests_logged = Throttle(REQUESTS_LOGGED_PER_S)
        self.admission = Admission()  # per client: a token bucket, and an answer for each refusal
        self.pub_status = session.declare_publisher(k.reset_status, encoding=MSGPACK)
        self.planners = client.PlannerPool(session, k)  # one replica per plan query, the next if it is gone
        me = str(session.zid())
        self.leader = Leadership(
            session, k.orchestrator_candidates, lambda leading: log("leading" if leading else "standby", candidate=me)
        )
        self.subs = [
            session.declare_subscriber(k.encoders_js, self.on_encoders),
            session.declare_subscriber(k.operating_state, self.on_state),
            session.declare_subscriber(k.reset, self.on_reset),
            session.declare_subscriber(k.estop, self.on_estop),
        ]

    # ----- callbacks (Zenoh threads) --------------------------------------------------------
    def offer(self, event) -> None:
        try:
            self.events.put_nowait(event)
        except queue.Full:
            self.dropped += 1
            if self.dropped <= 10 or self.dropped % 100 == 0:
                self.log("dropped", event=type(event).__name__, dropped_total=self.dropped)

    def on_encoders(self, sample: zenoh.Sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), EncodersMeasuredJs, mime_of(sample.encoding))
        except SchemaError:
            return
        self.machine.on_encoders(np.asarray(msg.q), time.monotonic())

    def on_state(self, sample: zenoh.Sample) -> None:
        try:
            self.offer(MotorsReported(decode(sample.payload.to_bytes(), OperatingState, mime_of(sample.encoding))))
        except SchemaError:
            return

    def on_reset(self, sample: zenoh.Sample) -> None:
        if not self.leader.leading():
            self.log("standby_ignored", key=self.keys.reset, leader=(self.leader.others() or ["?"])[0])
            return
        payload, mime = sample.payload.to_bytes(), mime_of(sample.encoding)
        now = time.monotonic()
        source = source_of(sample)
        verdict = self.admission.admit(source, now)
        if not verdict.admitted:
            return self._rate_limited(source, verdict, payload, mime, now)
        try:
            req = decode(payload, ResetRequest, mime)
        except SchemaError as exc:
            request_id = request_id_of(payload, mime) or "invalid"
            self.log("refused", key=self.keys.reset, code=exc.code, message=exc.message, request_id=request_id)
            return self.offer(RequestRefused(exc.code, exc.message, request_id))
        if self.requests_logged.allow():
            self.log("reset_requested", request_id=req.request_id, strategy=req.strategy, target=req.target)
        self.offer(ResetRequested(req))

    def _rate_limited(self, source: str, verdict, payload: bytes, mime: str, now: float) -> None:
        """A request over its client's rate: answered RATE_LIMITED under its own id, here
        (admission is ahead of the machine; a flood never reaches its queue), unless its
        client is over its answer budget too (then counted)."""
        a = self.admission
        if verdict.answer:
            rid = request_id_of(payload, mime) or "invalid"
            error = ErrorInfo(
                "RATE_LIMITED",
                f"more than {a.burst:g} reset requests at once or {a.rate:g} a second from this client: "
                f"retry in {verdict.retry_after_s:.2f} s",
            )
            self.pub_status.put(encode(ResetStatus(request_id=rid, phase="failed", stamp=now, error=error)))
        if a.refused <= 10 or a.refused % 100 == 0:
            self.log(
                "rate_limited",
                source=source,
                retry_after_s=round(verdict.retry_after_s, 3),
                refused_total=a.refused,
                unanswered_total=a.unanswered,
            )

    def on_estop(self, sample: zenoh.Sample) -> None:
        try:
            reason = decode(sample.payload.to_bytes(), Estop, mime_of(sample.encoding)).reason
        except SchemaError as exc:
            reason = f"malformed e-stop honoured ({exc.message})"  # an e-stop counts, whatever its payload
        self.log("estop", reason=reason)
        self.estop.set()

    def ask(self, action: AskPlanner) -> None:
        """A plan query on a worker thread; the answer comes back as an event."""
        req = PlanRequestMsg(q0=action.q0, qf=action.qf, timeout=action.timeout, metric=action.metric)
        try:
            got = self.planners.plan(req)
        except Exception as exc:  # a session error must still end the reset visibly
            got = ErrorInfo("INTERNAL", f"{type(exc).__name__}: {exc}")
        ok = isinstance(got, PlanReply)
        self.offer(PlanAnswered(action.request_id, action.attempt, got if ok else None, None if ok else got))

    # ----- the machine's thread -------------------------------------------------------------
    def carry_out(self, actions) -> None:
        k = self.keys
        for a in actions:
            if isinstance(a, Publish):
                st = a.status
                # A flood must not flood the log or the fabric.
                if st.error is not None and st.error.code in FLOOD_ANSWERS:
                    self.busy += st.error.code == "BUSY"
                    self.holdoff += st.error.code == "ESTOP_HOLDOFF"
                    if self.busy_published.allow():
                        self.pub_status.put(encode(st))
                    if (n := self.busy + self.holdoff) <= 10 or n % 100 == 0:
                        self.log(
                            "reset_busy",
                            request_id=st.request_id,
                            busy_total=self.busy,
                            holdoff_total=self.holdoff,
                            unpublished_total=self.busy_published.suppressed,
                            unlogged_requests_total=self.requests_logged.suppressed,
                        )
                    continue
                self.pub_status.put(encode(st))
                self.log(
                    "reset_" + st.phase,
                    request_id=st.request_id,
                    morphology=st.morphology,
                    error=None if st.error is None else st.error.code,
                    duration_s=st.duration_s,
                )
            elif isinstance(a, SendStateCommand):
                self.session.put(k.state_command, encode(a.command), encoding=MSGPACK)
                self.log("state_command", command=a.command.command)
            elif isinstance(a, SendMove):
                self.session.put(k.move_jp, encode(a.move), encoding=MSGPACK)
                self.log("move_sent", move_id=a.move.move_id, waypoints=len(a.move.waypoints), strategy=a.move.strategy)
            elif isinstance(a, AskPlanner):
                threading.Thread(target=self.ask, args=(a,), daemon=True, name=f"plan-{a.request_id}").start()

    def cycle(self) -> None:
        if self.estop.is_set():
            self.estop.clear()
            self._void_queued_resets()
            self.carry_out(self.machine.handle(EstopSeen()))
        try:
            self.carry_out(self.machine.handle(self.events.get(timeout=TICK_S)))
        except queue.Empty:
            pass
        self.carry_out(self.machine.tick())

    def _void_queued_resets(self) -> None:
        """Reset requests waiting when an e-stop comes are void: nothing asked before an
        e-stop may start moving after it. Other events stay, in order."""
        waiting = drain(self.events)
        void = sum(isinstance(ev, ResetRequested) for ev in waiting)
        for ev in waiting:
            if not isinstance(ev, ResetRequested):
                self.offer(ev)
        if void:
            self.log("superseded", by="estop", reset_requests=void)

    def run(self, stop: threading.Event, announce: Callable[[], None]) -> None:
        announce()  # subscribed to resets, and leader or standby known
        while not stop.is_set():
            self.cycle()

    def close(self) -> None:
        self.leader.close()
        self.planners.close()
        for s in self.subs:
            s.undeclare()
        self.carry_out(self.machine.handle(Shutdown()))  # a running reset is followed by nobody now: say so
        self.pub_status.undeclare()


def serve(cfg: StackConfig, log: EventLog):
    return serve_node(lambda session: OrchestratorNode(cfg, session, log))


def main(argv: list[str] | None = None) -> int:
    return service_main("orchestrator", __doc__.splitlines()[0], lambda cfg, _args, log: serve(cfg, log), argv)


if __name__ == "__main__":
    raise SystemExit(main())
