"""Plan throughput of the running stack: clients querying replicas at once."""

from __future__ import annotations

import threading
import time

import numpy as np

from qspm.bench.stats import percentiles
from schemas.messages import (
    PlanReply,
    PlanRequestMsg,
)
from services import client
from services.keys import Keys


def throughput(session, keys: Keys, clients: int = 8, seconds: float = 20.0, seed: int = 0, progress=None) -> dict:
    """Closed-loop plan load on a running stack: `clients` threads, each sending its next
    query when the last is answered, for `seconds`. Queries: Ex2-like PTP pairs between
    boundary states of A3 with the time metric (the planner's heavy case), spread over the
    planner replicas by the client pool (services/client.py)."""
    from planner.aspect import load_or_build
    from planner.geometry import load_geometry
    from planner.validity import ValidityChecker

    checker = ValidityChecker(load_geometry())
    aspect, _ = load_or_build(checker)
    pts = aspect.sample_boundary(24, np.random.default_rng(seed), checker=checker)
    pairs = [(a, b) for i, a in enumerate(pts) for j, b in enumerate(pts) if i != j]
    pool = client.PlannerPool(session, keys)
    time.sleep(0.5)  # the replicas' tokens (history) arrive
    replicas = pool.replicas()
    lat: list[float] = []
    errors: dict[str, int] = {}
    lock = threading.Lock()
    t_end = time.monotonic() + seconds

    def worker(k: int) -> None:
        i = k
        while time.monotonic() < t_end:
            a, b = pairs[i % len(pairs)]
            i += clients
            req = PlanRequestMsg(q0=a.tolist(), qf=b.tolist(), metric="time", timeout=1.0)
            t0 = time.perf_counter()
            got = pool.plan(req, timeout=5.0)
            dt = (time.perf_counter() - t0) * 1e3
            with lock:
                if isinstance(got, PlanReply):
                    lat.append(dt)
                else:
                    errors[got.code] = errors.get(got.code, 0) + 1
            if progress is not None:
                progress(len(lat))

    t0 = time.monotonic()
    threads = [threading.Thread(target=worker, args=(k,), daemon=True) for k in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(seconds + 30)
    wall = time.monotonic() - t0
    pool.close()
    return {
        "ok": bool(lat),
        "clients": clients,
        "seconds": round(wall, 3),
        "replicas": len(replicas),
        "answered": len(lat),
        "errors": errors,
        "queries_per_s": round(len(lat) / wall, 2),
        "latency_ms": percentiles(lat, 2) if lat else None,
        "per_replica": dict(sorted(pool.answered.items())),
        "spread": "one replica per query, in turn (PlannerPool over the replicas' liveliness tokens)",
    }
