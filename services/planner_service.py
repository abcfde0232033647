"""Planning service: the queryable planner/plan, stateless, so it can run as many replicas.

PlanRequestMsg in, PlanReply or ErrorReply out, in the request's encoding (MessagePack, or
JSON when asked in JSON). q0 defaults to the latest measured state, qf to Q_C. The Zenoh
callback only hands each query to WORKERS threads through a bounded backlog (BUSY when it is
full); `Planner.plan` is safe to run from several at once. Resets are not run here: the
orchestrator asks a planner like any client.

Replicas: Zenoh does not spread queries. Queryables that do not say `complete` all get
every query (N replicas, N times the work); complete ones get them all at the first one.
So each replica serves planner/plan as complete (a plain client is
answered by one replica, and by another when that one goes), and also its own key
planner/replicas/{zid}, with a liveliness token there: qspm's clients (services/client.py,
PlannerPool) list the replicas and take turns, and retry on the next when one is gone.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from collections.abc import Callable

import numpy as np
import zenoh

from motion.budget import planning_tube
from planner.api import Planner, PlanRequest
from planner.aspect import load_or_build
from planner.validity import ValidityChecker
from schemas.messages import (
    JSON,
    MSGPACK,
    EncodersMeasuredJs,
    PlanRequestMsg,
    SchemaError,
    decode,
    effective_mime,
    encode,
    error_reply,
    mime_of,
)
from services.config import StackConfig, load_device_and_geometry
from services.keys import Keys
from services.log import EventLog
from services.runtime import serve_node, service_main
from services.warmup import compiling

STALE_S = 0.25  # a default q0 must be at most this old
WORKERS = 2  # threads answering plan queries (Planner.plan is thread-safe; this machine kind has 2 cores)
BACKLOG = 64  # queries waiting for a worker; beyond it a query is answered BUSY at once


def answer(planner: Planner, payload: bytes | None, mime: str, latest_q) -> tuple[bytes, str, str]:
    """One query: (reply bytes, reply encoding, outcome code for the log). No Zenoh in here."""
    reply_mime = JSON if effective_mime(payload or b"", mime) == JSON else MSGPACK  # JSON asked, JSON answered
    try:
        req = decode(payload if payload is not None else b"\x80", PlanRequestMsg, mime)
    except SchemaError as exc:
        return encode(error_reply(exc.code, exc.message), reply_mime), reply_mime, exc.code
    q0 = np.asarray(req.q0) if req.q0 is not None else latest_q()
    if q0 is None:
        out, code = error_reply("STALE_STATE", "no q0 given and no fresh encoder data"), "STALE_STATE"
    else:
        res = planner.plan(PlanRequest.of(req, q0))
        out = res.reply()
        code = "OK" if res.ok else res.error.code
    return encode(out, reply_mime), reply_mime, code


class PlannerNode:
    """One replica: planner/plan and its own replica key answered by WORKERS threads through
    a bounded backlog, the encoder feed kept for a default q0, a liveliness token per replica."""

    def __init__(self, cfg: StackConfig, session: zenoh.Session, planner: Planner, log: EventLog) -> None:
        self.planner, self.log = planner, log
        self.keys = keys = Keys(cfg.dev)
        self._latest: tuple = (None, -math.inf)  # q, monotonic stamp: one atomic swap per sample
        self.backlog: queue.Queue = queue.Queue(maxsize=BACKLOG)
        self.busy = self.refused = 0  # queries answered BUSY, refused as invalid
        self._stop = threading.Event()
        self.workers = [
            threading.Thread(target=self._work, daemon=True, name=f"plan-worker-{k}") for k in range(WORKERS)
        ]
        for w in self.workers:
            w.start()
        self.replica = keys.plan_replica(str(session.zid()))
        self.sub = session.declare_subscriber(keys.encoders_js, self.on_encoders)
        self.queryables = [
            session.declare_queryable(keys.plan, self.on_plan, complete=True),
            session.declare_queryable(self.replica, self.on_plan, complete=True),
        ]
        self.token = session.liveliness().declare_token(self.replica)
        log("replica", key=self.replica)

    # ----- callbacks (Zenoh threads) --------------------------------------------------------
    def on_encoders(self, sample: zenoh.Sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), EncodersMeasuredJs, mime_of(sample.encoding))
        except SchemaError:
            return
        self._latest = (np.asarray(msg.q), time.monotonic())

    def on_plan(self, query: zenoh.Query) -> None:
        """Only hand the query (kept alive) to a worker, or answer BUSY at once when the
        backlog is full. A callback that planned here would hold the session's thread, and a
        flood of queries would cost the replica its lease."""
        try:
            self.backlog.put_nowait(query)
        except queue.Full:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            mime = JSON if effective_mime(payload, mime_of(query.encoding)) == JSON else MSGPACK
            query.reply(
                query.key_expr, encode(error_reply("BUSY", f"{BACKLOG} plan queries waiting"), mime), encoding=mime
            )
            query.drop()
            self.busy += 1
            if self.busy % 100 == 1:
                self.log("plan_busy", busy_total=self.busy)

    # ----- workers ---------------------------------------------------------------------------
    def latest_q(self) -> np.ndarray | None:
        q, stamp = self._latest
        return None if q is None or time.monotonic() - stamp > STALE_S else q.copy()

    def _work(self) -> None:
        while not self._stop.is_set():
            try:
                query = self.backlog.get(timeout=0.2)
            except queue.Empty:
                continue
            self.handle(query)

    def handle(self, query: zenoh.Query) -> None:
        mime = mime_of(query.encoding) if query.payload is not None else MSGPACK
        payload = query.payload.to_bytes() if query.payload is not None else None
        try:
            data, reply_mime, code = answer(self.planner, payload, mime, self.latest_q)
        except Exception as exc:  # a bug must still answer, never leave the client waiting
            data, reply_mime, code = (
                encode(error_reply("INTERNAL", f"{type(exc).__name__}: {exc}")),
                MSGPACK,
                "INTERNAL",
            )
        try:
            query.reply(query.key_expr, data, encoding=reply_mime)
        finally:
            # The final response goes when the query is dropped, so it is dropped here, not
            # whenever Python lets go of it: a client waiting for the end of its get must not
            # wait for the next query.
            query.drop()
        if code == "INVALID_REQUEST":
            self.refused += 1
            if self.refused <= 100 or self.refused % 100 == 0:
                self.log("plan_refused", code=code, refused_total=self.refused)
        elif code != "OK":
            self.log("plan_failed", code=code)

    # ----- lifecycle ---------------------------------------------------------------------------
    def run(self, stop: threading.Event, announce: Callable[[], None]) -> None:
        announce()
        stop.wait()

    def close(self) -> None:
        self.token.undeclare()
        for q in self.queryables:
            q.undeclare()
        self.sub.undeclare()
        self._stop.set()
        for w in self.workers:
            w.join(timeout=5)


def serve(cfg: StackConfig, log: EventLog):
    loaded = load_device_and_geometry(cfg)
    checker = ValidityChecker(loaded.geometry)
    with compiling(log, "planner"):
        log("loading", what="aspect A3 grid")
        aspect, _ = load_or_build(checker)
        planner = Planner(checker, aspect, tube=planning_tube(loaded.device))
        log("loading", what="planner fields and kernels")
        planner.warm_up()  # compiled kernels and the field to Q_C, before the token says "ready"
    return serve_node(lambda session: PlannerNode(cfg, session, planner, log))


def main(argv: list[str] | None = None) -> int:
    return service_main("planner", __doc__.splitlines()[0], lambda cfg, _args, log: serve(cfg, log), argv)


if __name__ == "__main__":
    raise SystemExit(main())
