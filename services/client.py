"""A client of a running qspm stack: what the CLI, the benchmarks, the tests and the
orchestrator use to talk to the services. Only Zenoh and the schemas, nothing else.

- `wait_ready`: the services whose liveliness tokens are up (readiness, not log scraping);
- `plan`: a plan query on planner/plan, the reply decoded (first answer of any replica);
- `reset_and_wait`: put a reset and follow its reset/status to the end;
- `status`: live services, the motor state and the measured joints.
"""

from __future__ import annotations

import itertools
import threading
import time
import uuid
from dataclasses import dataclass, field

import zenoh

from schemas.messages import (
    MSGPACK,
    EncodersMeasuredJs,
    ErrorInfo,
    ErrorReply,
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
)
from services.config import StackConfig
from services.keys import Keys
from services.runtime import zenoh_config

TERMINAL = ("done", "failed", "aborted")


def open_session(cfg: StackConfig, wait_s: float = 0.0) -> zenoh.Session:
    """A client session to the stack's router (close it, or use it in a `with` block). A
    client cannot open while no router listens: with wait_s > 0, retry that long (a router
    that is starting)."""
    end = time.monotonic() + wait_s
    while True:
        try:
            return zenoh.open(zenoh_config(cfg))
        except zenoh.ZError:
            if time.monotonic() >= end:
                raise
            time.sleep(0.1)


def alive(session: zenoh.Session, keys: Keys, timeout: float = 1.0) -> set[str]:
    """Names of the services whose liveliness tokens are declared now."""
    out = set()
    for r in session.liveliness().get(keys.alive("*"), timeout=timeout):
        if r.ok is not None:
            out.add(str(r.ok.key_expr).rsplit("/", 1)[-1])
    return out


def wait_ready(
    session: zenoh.Session,
    keys: Keys,
    services: set[str] | tuple[str, ...],
    timeout: float = 60.0,
    give_up=lambda: False,
) -> set[str]:
    """Wait until every named service is alive, or `give_up()` says stop (e.g. a process of the
    stack died); returns the live set (check it: may be short)."""
    wanted = set(services)
    end = time.monotonic() + timeout
    up: set[str] = set()
    while time.monotonic() < end and not give_up():
        up = alive(session, keys, timeout=min(1.0, max(0.1, end - time.monotonic())))
        if wanted <= up:
            return up
        time.sleep(0.1)
    return up


def plan(
    session: zenoh.Session, keys: Keys, request: PlanRequestMsg, timeout: float | None = None, key: str | None = None
) -> PlanReply | ErrorInfo:
    """Ask planner/plan (or one replica's key); the first answer wins. Errors come back as
    ErrorInfo (the planner's, or NO_PLANNER when nobody answered)."""
    wait = (request.timeout + 2.0) if timeout is None else timeout
    key = key or keys.plan
    replies = session.get(
        key, payload=encode(request), encoding=MSGPACK, timeout=wait, consolidation=zenoh.ConsolidationMode.NONE
    )
    for r in replies:
        if r.ok is not None:
            return plan_answer(r.ok)
    return ErrorInfo("NO_PLANNER", f"no planner answered on {key} within {wait:.1f} s")


def plan_answer(sample: zenoh.Sample) -> PlanReply | ErrorInfo:
    """One planner answer, decoded by its encoding: the plan, or the planner's error
    (INVALID_REPLY when it is neither)."""
    data, mime = sample.payload.to_bytes(), mime_of(sample.encoding)
    try:
        return decode(data, PlanReply, mime)
    except SchemaError:
        try:
            return decode(data, ErrorReply, mime).error
        except SchemaError as exc:
            return ErrorInfo("INVALID_REPLY", exc.message)


def estop(session: zenoh.Session, keys: Keys, reason: str = "") -> None:
    """Put an e-stop ahead of everything else the session sends: real-time priority (Zenoh
    keeps one queue per priority, so a burst of other messages does not hold it back),
    express (not batched) and never dropped under congestion."""
    session.put(
        keys.estop,
        encode(Estop(reason=reason)),
        encoding=MSGPACK,
        priority=zenoh.Priority.REAL_TIME,
        express=True,
        congestion_control=zenoh.CongestionControl.BLOCK,
    )


class PlannerPool:
    """Plan queries spread over the live planner replicas, one replica per query in turn.

    The replicas are known from their liveliness tokens (planner/replicas/{zid}), kept up to
    date by a subscriber; a replica that gave no answer is skipped and the query goes to the
    next, so queries are answered while replicas come and go. With no replica known, the
    shared planner/plan key. Thread-safe: several callers may plan at once."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.session, self.keys = session, keys
        self._replicas: list[str] = []
        self._next = 0
        self.answered: dict[str, int] = {}  # replica key -> queries it answered (for benchmarks)
        self._lock = threading.Lock()
        self._sub = session.liveliness().declare_subscriber(keys.plan_replicas, self._on_token, history=True)

    def _on_token(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT and key not in self._replicas:
                self._replicas.append(key)
                self._replicas.sort()
            elif sample.kind == zenoh.SampleKind.DELETE and key in self._replicas:
                self._replicas.remove(key)

    def replicas(self) -> list[str]:
        with self._lock:
            return list(self._replicas)

    def _turn(self) -> list[str]:
        """This query's order of replicas: the next in turn first, then the others."""
        with self._lock:
            n = len(self._replicas)
            if not n:
                return []
            k = self._next % n
            self._next += 1
            return self._replicas[k:] + self._replicas[:k]

    def plan(self, request: PlanRequestMsg, timeout: float | None = None) -> PlanReply | ErrorInfo:
        order = self._turn()
        got: PlanReply | ErrorInfo = ErrorInfo("NO_PLANNER", "no planner replica")
        for key in order:
            got = plan(self.session, self.keys, request, timeout, key=key)
            if not (isinstance(got, ErrorInfo) and got.code in ("NO_PLANNER", "BUSY")):  # else: the next replica
                with self._lock:
                    self.answered[key] = self.answered.get(key, 0) + 1
                return got
        return got if order else plan(self.session, self.keys, request, timeout)

    def close(self) -> None:
        self._sub.undeclare()


@dataclass
class ResetOutcome:
    request_id: str
    phases: list[str] = field(default_factory=list)
    statuses: list[ResetStatus] = field(default_factory=list)
    final: ResetStatus | None = None
    wall_s: float = 0.0
    put_at: float = 0.0  # time.monotonic() when the request was put

    @property
    def ok(self) -> bool:
        return self.final is not None and self.final.phase == "done"


_reset_sn = itertools.count(1)


def put_reset(session: zenoh.Session, keys: Keys, request: ResetRequest) -> None:
    """Put a reset request saying which session sent it (its source info): the orchestrator
    admits requests per client (services/admission.py), and this client's bursts then never
    share a bucket with another's flood."""
    pub = session.declare_publisher(keys.reset, encoding=MSGPACK)
    try:
        pub.put(encode(request), source_info=zenoh.SourceInfo(pub.id, next(_reset_sn)))
    finally:
        pub.undeclare()


def reset_and_wait(
    session: zenoh.Session,
    keys: Keys,
    target: list[float] | None = None,
    strategy: str = "paper",
    timeout: float = 120.0,
    request_id: str | None = None,
    on_status=None,
    metric: str = "time",
) -> ResetOutcome:
    """Put a reset request and follow its status until done / failed / aborted (or timeout:
    then `final` is the last status seen, or None)."""
    rid = request_id or uuid.uuid4().hex[:12]
    out = ResetOutcome(rid)
    ended = threading.Event()
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        try:
            st = decode(sample.payload.to_bytes(), ResetStatus, mime_of(sample.encoding))
        except SchemaError:
            return
        if st.request_id != rid:
            return
        with lock:
            out.phases.append(st.phase)
            out.statuses.append(st)
            out.final = st
        if on_status is not None:
            on_status(st)
        if st.phase in TERMINAL:
            ended.set()

    sub = session.declare_subscriber(keys.reset_status, on_sample)
    try:
        # No wait needed: the subscription and the request travel on the same link to the
        # router, in order, so the router knows the subscriber before any status exists.
        t0 = out.put_at = time.monotonic()
        put_reset(session, keys, ResetRequest(request_id=rid, target=target, strategy=strategy, metric=metric))
        ended.wait(timeout)
        out.wall_s = time.monotonic() - t0
    finally:
        sub.undeclare()
    return out


@dataclass
class StackStatus:
    services: list[str]
    motors: OperatingState | None
    encoders: EncodersMeasuredJs | None


def status(session: zenoh.Session, keys: Keys, listen_s: float = 0.6) -> StackStatus:
    """Live services, and the latest motor state and joint reading heard within listen_s."""
    seen: dict = {}
    lock = threading.Lock()

    def grab(kind, name):
        def cb(sample: zenoh.Sample) -> None:
            try:
                msg = decode(sample.payload.to_bytes(), kind, mime_of(sample.encoding))
            except SchemaError:
                return
            with lock:
                seen[name] = msg

        return cb

    subs = [
        session.declare_subscriber(keys.operating_state, grab(OperatingState, "motors")),
        session.declare_subscriber(keys.encoders_js, grab(EncodersMeasuredJs, "encoders")),
    ]
    try:
        services = sorted(alive(session, keys))
        time.sleep(listen_s)
    finally:
        for s in subs:
            s.undeclare()
    with lock:
        return StackStatus(services, seen.get("motors"), seen.get("encoders"))
