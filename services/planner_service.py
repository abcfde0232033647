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

from planner.api import Planner, PlanRequest, PlanResult
from planner.aspect import load_or_build
from planner.validity import ValidityChecker
from schemas.messages import (
    JSON,
    MSGPACK,
    Certificate,
    EncodersMeasuredJs,
    PlanReply,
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
from services.runtime import service_main
from services.warmup import compiling

STALE_S = 0.25  # a default q0 must be at most this old
WORKERS = 2  # threads answering plan queries (Planner.plan is thread-safe; this machine kind has 2 cores)
BACKLOG = 64  # queries waiting for a worker; beyond it a query is answered BUSY at once


def plan_reply(res: PlanResult) -> PlanReply:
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
            cells=c.cells,
            exact_parts=c.exact_parts,
            by_cells=min(1.0, c.by_cells),
        ),
    )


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
        qf = None if req.qf is None else np.asarray(req.qf)
        res = planner.plan(PlanRequest(q0, qf, planner=req.planner, metric=req.metric, timeout=req.timeout, seed=req.seed))
        out = plan_reply(res) if res.ok else error_reply(res.error.code, res.error.message)
        code = "OK" if res.ok else res.error.code
    return encode(out, reply_mime), reply_mime, code


def serve(cfg: StackConfig, log: EventLog):
    loaded = load_device_and_geometry(cfg)
    checker = ValidityChecker(loaded.geometry)
    with compiling(log, "planner"):
        log("loading", what="aspect A3 grid")
        aspect, _ = load_or_build(checker)
        planner = Planner(checker, aspect)
        log("loading", what="planner fields and kernels")
        planner.warm_up()  # compiled kernels and the field to Q_C, before the token says "ready"
    keys = Keys(cfg.dev)

    def loop(session: zenoh.Session, stop: threading.Event, announce: Callable[[], None]) -> None:
        latest: list = [None, -math.inf]  # q, monotonic stamp: one atomic swap per sample

        def latest_q():
            q, stamp = latest
            return None if q is None or time.monotonic() - stamp > STALE_S else q.copy()

        def on_encoders(sample: zenoh.Sample) -> None:
            try:
                msg = decode(sample.payload.to_bytes(), EncodersMeasuredJs, mime_of(sample.encoding))
            except SchemaError:
                return
            latest[:] = [np.asarray(msg.q), time.monotonic()]

        backlog: queue.Queue = queue.Queue(maxsize=BACKLOG)
        counts = {"busy": 0, "refused": 0}

        def on_plan(query: zenoh.Query) -> None:
            """On the Zenoh thread: only hand the query (kept alive) to a worker, or answer BUSY
            at once when the backlog is full. A callback that planned here would hold the
            session's thread, and a flood of queries would cost the replica its lease."""
            try:
                backlog.put_nowait(query)
            except queue.Full:
                payload = query.payload.to_bytes() if query.payload is not None else b""
                mime = JSON if effective_mime(payload, mime_of(query.encoding)) == JSON else MSGPACK
                query.reply(query.key_expr, encode(error_reply("BUSY", f"{BACKLOG} plan queries waiting"), mime),
                            encoding=mime)  # fmt: skip
                query.drop()
                counts["busy"] += 1
                if counts["busy"] % 100 == 1:
                    log("plan_busy", busy_total=counts["busy"])

        def work() -> None:
            while not stop.is_set():
                try:
                    query = backlog.get(timeout=0.2)
                except queue.Empty:
                    continue
                handle(query)

        def handle(query: zenoh.Query) -> None:
            mime = mime_of(query.encoding) if query.payload is not None else MSGPACK
            payload = query.payload.to_bytes() if query.payload is not None else None
            try:
                data, reply_mime, code = answer(planner, payload, mime, latest_q)
            except Exception as exc:  # a bug must still answer, never leave the client waiting
                data, reply_mime, code = encode(error_reply("INTERNAL", f"{type(exc).__name__}: {exc}")), MSGPACK, "INTERNAL"
            try:
                query.reply(query.key_expr, data, encoding=reply_mime)
            finally:
                # The final response goes when the query is dropped, not when Python lets go
                # of it: work()'s loop variable kept the last query alive until the next one,
                # and a client waiting for the end of its get (zenoh-cli, a list() of the
                # replies) waited out its whole timeout.
                query.drop()
            if code == "INVALID_REQUEST":
                counts["refused"] += 1
                if counts["refused"] <= 100 or counts["refused"] % 100 == 0:
                    log("plan_refused", code=code, refused_total=counts["refused"])
            elif code != "OK":
                log("plan_failed", code=code)

        workers = [threading.Thread(target=work, daemon=True, name=f"plan-worker-{k}") for k in range(WORKERS)]
        for w in workers:
            w.start()

        replica = keys.plan_replica(str(session.zid()))
        sub = session.declare_subscriber(keys.encoders_js, on_encoders)
        qables = [session.declare_queryable(keys.plan, on_plan, complete=True),
                  session.declare_queryable(replica, on_plan, complete=True)]  # fmt: skip
        token = session.liveliness().declare_token(replica)
        log("replica", key=replica)
        announce()
        try:
            stop.wait()
        finally:
            token.undeclare()
            for q in qables:
                q.undeclare()
            sub.undeclare()
            for w in workers:
                w.join(timeout=5)

    return loop


def main(argv: list[str] | None = None) -> int:
    return service_main("planner", __doc__.splitlines()[0], lambda cfg, _args, log: serve(cfg, log), argv)


if __name__ == "__main__":
    raise SystemExit(main())
