"""`qspm bench soak`: the stack under a long, mixed load, and what its encoder feed and its
users got.

A stack of its own on the simulated device, with the recorder and the viz service (and a
Foxglove client on it), a second client reading every stream, remote plan queries, two busy
loops beside it, and for the chosen time: random resets inside A3 (a share of them sent the
instant the previous one ended, a share e-stopped at a random moment), and every
`flood_every_s` a burst of hostile puts on the reset key from a client of its own, followed at
once by a reset home. Reported: the feed's inter-arrival times at the motor service (the
service's own histogram, services/feed_timing.py: p50, p99, p99.99, max), the watchdog's
stops (`STALE_STATE`), every reset's outcome, the resets that got no status at all, and the
resets after a flood.
"""

from __future__ import annotations

import math
import subprocess
import sys
import threading
import time
import uuid
from collections import Counter
from pathlib import Path

import numpy as np

from drivers.realtime import expected
from motion.model import STRATEGIES
from qspm.bench.safety import ESTOP_HOLDOFF_S, _pick, _targets
from qspm.harness import Running, Trace
from schemas.messages import MSGPACK, Estop, ResetRequest, SchemaError, decode, encode
from services import client
from services.keys import Keys
from services.log import read_events

ANSWER_S = 5.0  # a reset with no status at all after this long is unanswered
RESET_TIMEOUT_S = 120.0
IMMEDIATE_SHARE = 0.3  # resets sent the instant the previous one ended
ESTOP_SHARE = 0.1
FLOOD_N = 2000
FLOOD_EVERY_S = 60.0
PLAN_EVERY_S = 0.5
BUSY_LOOP = "while True: pass"
OPERATOR, FLOODER, READER = "operator-soak", "operator-flooder", "observer-reader"  # the lab's principals it acts as


def _as(cfg, principal: str):
    """The stack's client configuration as one of the soak's principals."""
    from dataclasses import replace

    return replace(cfg, security=replace(cfg.security, principal=principal))


def soak(
    seconds: float,
    port: int = 17476,
    seed: int = 0,
    flood_every_s: float = FLOOD_EVERY_S,
    flood_n: int = FLOOD_N,
    busy_loops: int = 2,
    progress=None,
    keep_logs: Path | None = None,
    containers: bool = False,
) -> dict:
    """Run the soak (module docstring) on a stack of its own (`containers`: docker/compose.yaml,
    the image built first); its report."""
    import os
    import tempfile

    from services import certs

    with tempfile.TemporaryDirectory(prefix="qspm-soak-") as tmp:
        # A lab of its own, as deployed: mutual TLS and access control, the resets and the
        # floods from operators' sessions, the second reader an observer.
        hosts = ["localhost", "127.0.0.1", "router"]
        certs.init(Path(tmp) / "certs", ["soak", "flooder"], ["reader", "local"], hosts)
        before = os.environ.get("QSPM_CERTS")
        os.environ["QSPM_CERTS"] = str(Path(tmp) / "certs")  # (the stack and the processes beside it read it)
        logs = Path(tmp) / "logs"
        try:
            with _stack(containers, port, Path(tmp), logs) as stack:  # (its logs kept in `logs` once stopped)
                operator = client.open_session(_as(stack.cfg, OPERATOR))
                beside = _Beside(stack.cfg, stack.viz, busy_loops)
                try:
                    out = _campaign(operator, stack.cfg, stack.keys, seconds, seed, flood_every_s, flood_n, progress)
                finally:
                    side = beside.stop()
                    operator.close()
        finally:
            if before is None:
                os.environ.pop("QSPM_CERTS", None)
            else:
                os.environ["QSPM_CERTS"] = before
        if keep_logs is not None:  # the services' own logs, for what the summary does not say
            import shutil

            shutil.copytree(logs, keep_logs / "logs", dirs_exist_ok=True)
        out["beside"] = side
        out |= _from_logs(logs)
    out["targets"] = {
        "max_inter_arrival_25ms": out["feed"] is not None and out["feed"]["max_ms"] <= 25.0,
        "no_watchdog_stop": out["watchdog_stops"] == 0,
        "no_unanswered": out["unanswered"] == 0,
        "every_reset_after_a_flood_done": all(r == "done" for r in out["after_flood"]),
    }
    out["ok"] = all(out["targets"].values())
    out["stack"] = "containers" if containers else "processes"
    out["realtime"] = stack.realtime  # False: the motion's path fell back to nice values
    return out


class _Processes:
    """`qspm up` on this host (TLS, the recorder, the viz service), as the soak drives it; its
    logs copied to `logs` once it stopped (the motor's last word on its feed included)."""

    def __init__(self, port: int, tmp: Path, logs: Path) -> None:
        self.running = Running(port, record=tmp / "soak.mcap", up_args=["--viz", str(port + 1)], insecure=False)
        self.logs = logs
        self.realtime = expected()  # (as root, the host's processes get it)

    def __enter__(self) -> _Processes:
        self.running.__enter__()
        self.cfg, self.keys, self.viz = self.running.cfg, self.running.keys, self.running.info.get("viz")
        return self

    def __exit__(self, *exc) -> None:
        import shutil

        self.running.__exit__(*exc)
        shutil.copytree(Path(self.running.info["logs"]), self.logs, dirs_exist_ok=True)


def _stack(containers: bool, port: int, tmp: Path, logs: Path):
    if containers:
        from qspm.bench.containers import Compose

        return Compose(port, tmp / "certs", logs)
    return _Processes(port, tmp, logs)


def _from_logs(logs: Path) -> dict:
    """What the motor service's log says: its feed, the watchdog's stops, the late readings,
    how long moves took to compile."""
    motor = logs / "motor.log"
    states = read_events(motor, "state")  # a watchdog stop faults the controller: STALE_STATE
    gaps = read_events(motor, "encoder_gap")
    accepted = read_events(motor, "move_accepted")
    return {
        "feed": _feed(motor),
        "watchdog_stops": sum(1 for e in states if e.get("state") == "FAULT" and e.get("error") == "STALE_STATE"),
        "encoder_gaps_logged": len(gaps),
        "largest_gaps": sorted(
            ({k: g.get(k) for k in ("gap_ms", "transit_ms", "state")} for g in gaps), key=lambda g: -g["gap_ms"]
        )[:10],
        "move_compile_ms": _pct([m.get("compile_ms", m.get("ms")) for m in accepted if "compile_ms" in m or "ms" in m]),
    }


def _pct(values: list[float]) -> dict | None:
    from qspm.bench.stats import percentiles

    return percentiles(values, 2, with_max=True) if values else None


def _feed(motor_log: Path) -> dict | None:
    """The motor service's last word on its feed (it logs the whole run's histogram)."""
    timings = read_events(motor_log, "feed_timing")
    return None if not timings else {k: v for k, v in timings[-1].items() if k not in ("ts", "service", "event")}


class _Beside:
    """What runs beside the stack: busy loops, a reader of every stream, a Foxglove client,
    remote plan queries; each a process of its own (a thread here would share the bench's GIL)."""

    def __init__(self, cfg, viz: str | None, busy_loops: int) -> None:
        import multiprocessing

        spawn = multiprocessing.get_context("spawn")
        self.stop_event = spawn.Event()
        self.counts = spawn.Array("l", 3)  # samples read, Foxglove messages, plan answers
        self.busy = [subprocess.Popen([sys.executable, "-c", BUSY_LOOP]) for _ in range(busy_loops)]
        args = (cfg, viz, self.stop_event, self.counts)
        self.procs = [spawn.Process(target=f, args=args, daemon=True) for f in (_read_all, _foxglove, _plan_queries)]
        for p in self.procs:
            p.start()

    def stop(self) -> dict:
        self.stop_event.set()
        for p in self.procs:
            p.join(20)
            if p.is_alive():
                p.kill()
        for b in self.busy:
            b.kill()
            b.wait(10)
        return {
            "busy_loops": len(self.busy),
            "reader_samples": self.counts[0],
            "foxglove_messages": self.counts[1],
            "plan_answers": self.counts[2],
        }


def _read_all(cfg, _viz, stop, counts) -> None:
    """A second client subscribed to every stream of the device."""
    session = client.open_session(_as(cfg, READER))
    try:

        def on(_sample) -> None:
            counts[0] += 1

        sub = session.declare_subscriber(f"{Keys(cfg.dev).base}/**", on)
        stop.wait()
        sub.undeclare()
    finally:
        session.close()


def _foxglove(_cfg, viz, stop, counts) -> None:
    """A Foxglove client on the viz service, subscribed to every channel it offers."""
    if not viz:
        return
    from qspm.bench.foxglove_client import Foxglove

    fox = Foxglove(viz)
    try:
        fox.pump(1.0)
        fox.subscribe_all()
        while not stop.is_set():
            fox.pump(0.5)
            counts[1] += sum(len(v) for v in fox.got.values())
            fox.got = {}  # counted, not kept
    finally:
        fox.close()


def _plan_queries(cfg, _viz, stop, counts) -> None:
    """Remote plan queries, one every PLAN_EVERY_S, home to one of Table 1's points and back."""
    from planner.geometry import load_geometry
    from planner.paper import TABLE1_DEG
    from schemas.messages import PlanReply, PlanRequestMsg

    home = load_geometry().q_home.tolist()
    session = client.open_session(_as(cfg, OPERATOR))
    keys = Keys(cfg.dev)
    try:
        i = 0
        while not stop.wait(PLAN_EVERY_S):
            point = np.radians(TABLE1_DEG[i % len(TABLE1_DEG)]).tolist()
            q0, qf = (home, point) if i % 2 == 0 else (point, home)
            if isinstance(client.plan(session, keys, PlanRequestMsg(q0=q0, qf=qf, timeout=1.0)), PlanReply):
                counts[2] += 1
            i += 1
    finally:
        session.close()


def _hostile_flood(cfg, n: int, seed: int) -> None:
    """A client of its own: n hostile payloads on the reset key as fast as the session takes them."""
    from qspm.fuzz.messages import _bytewise

    rng = np.random.default_rng(seed)
    valid = encode(ResetRequest(request_id="hostile", target=[0.0, 0.0, 0.0]))
    payloads: list[bytes] = []
    while len(payloads) < n:
        p = _bytewise(rng, valid) if len(payloads) % 2 else rng.bytes(int(rng.integers(1, 200)))
        try:
            decode(p, ResetRequest, MSGPACK)
            continue  # a mutation that is still a valid request would be a legitimate reset: not sent
        except SchemaError:
            payloads.append(p)
    session = client.open_session(_as(cfg, FLOODER))
    try:
        import zenoh

        for p in payloads:
            session.put(Keys(cfg.dev).reset, p, encoding=MSGPACK, congestion_control=zenoh.CongestionControl.BLOCK)
    finally:
        session.close()


def _campaign(session, cfg, keys: Keys, seconds: float, seed: int, flood_every_s, flood_n, progress) -> dict:
    """Resets until `seconds` are up, a flood every `flood_every_s`; the outcomes."""
    import multiprocessing

    from planner.aspect import load_or_build
    from planner.geometry import load_geometry
    from planner.validity import ValidityChecker

    rng = np.random.default_rng(seed)
    checker = ValidityChecker(load_geometry())
    aspect, _ = load_or_build(checker)
    inside = _targets(aspect, checker, rng)["inside"]
    trace = Trace(session, keys)
    rows: list[dict] = []
    after_flood: list[str] = []
    floods = 0
    t0 = time.monotonic()
    next_flood = t0 + flood_every_s if flood_every_s > 0 else math.inf
    spawn = multiprocessing.get_context("spawn")
    try:
        while time.monotonic() - t0 < seconds:
            flood_now = time.monotonic() >= next_flood
            if flood_now:
                p = spawn.Process(target=_hostile_flood, args=(cfg, flood_n, seed + floods), daemon=True)
                p.start()
                p.join(120)
                floods += 1
                next_flood = time.monotonic() + flood_every_s
            with trace.lock:
                q = np.array(trace.samples[-1][1]) if trace.samples else np.zeros(3)
            target = None if flood_now else _pick(inside, q, rng).tolist()
            if not flood_now and rng.random() >= IMMEDIATE_SHARE:
                time.sleep(float(rng.uniform(0.0, 0.3)))
            strategy = "paper" if flood_now else str(rng.choice(STRATEGIES))
            estop = not flood_now and rng.random() < ESTOP_SHARE
            row = _one_reset(session, keys, trace, target, strategy, estop, rng)
            rows.append(row)
            if flood_now:
                after_flood.append(row["outcome"])
            if progress is not None:
                progress(time.monotonic() - t0, seconds, row)
    finally:
        trace.close()
    outcomes = Counter(r["outcome"] for r in rows)
    return {
        "seconds": round(time.monotonic() - t0, 1),
        "resets": len(rows),
        "outcomes": dict(sorted(outcomes.items())),
        "unanswered": outcomes.get("unanswered", 0),
        "floods": floods,
        "flood_puts": flood_n,
        "after_flood": after_flood,
        "estops": sum(r["estop"] for r in rows),
        "reset_seconds": _pct([r["seconds"] for r in rows if r["outcome"] == "done"]),
    }


def _one_reset(session, keys: Keys, trace: Trace, target, strategy: str, estop: bool, rng) -> dict:
    """One reset: put, its first status within ANSWER_S (else unanswered), its end."""
    rid = "soak-" + uuid.uuid4().hex[:10]
    timer, sent = None, []

    def estop_now() -> None:
        sent.append(time.monotonic())
        session.put(keys.estop, encode(Estop(reason="soak")))

    t0 = time.monotonic()
    client.put_reset(session, keys, ResetRequest(request_id=rid, target=target, strategy=strategy))
    if estop:
        timer = threading.Timer(float(rng.uniform(0.2, 2.0)), estop_now)
        timer.start()
    outcome = "timeout"
    while (waited := time.monotonic() - t0) < RESET_TIMEOUT_S:
        with trace.lock:
            got = list(trace.status.get(rid, []))
        if not got and waited > ANSWER_S:
            outcome = "unanswered"
            break
        end = next((s for s in got if s.phase in ("done", "failed", "aborted")), None)
        if end is not None:
            outcome = end.phase if end.error is None else f"{end.phase}:{end.error.code}"
            break
        time.sleep(0.005)
    if timer is not None:
        timer.cancel()
        timer.join()
    if sent:  # the orchestrator takes resets again after its hold-off
        time.sleep(max(0.0, sent[0] + ESTOP_HOLDOFF_S + 0.05 - time.monotonic()))
    return {"outcome": outcome, "strategy": strategy, "estop": bool(sent), "seconds": round(time.monotonic() - t0, 3)}


def print_progress(elapsed: float, total: float, row: dict) -> None:
    print(f"soak: {elapsed:6.0f}/{total:.0f} s {row['outcome']}", file=sys.stderr, flush=True)
