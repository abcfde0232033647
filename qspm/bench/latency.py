"""Latency of the running stack: e-stop and stale feed to quick stop on every drive, a plan's
round trip against the bare fabric's. Numbers go to JSON, nothing is asserted."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from planner.paper import TABLE1_DEG
from qspm.bench.stats import percentiles
from qspm.harness import Running, Trace, reset
from schemas.messages import (
    MSGPACK,
    PlanReply,
    PlanRequestMsg,
    StateCommand,
    encode,
)
from services import client
from services.keys import Keys
from services.log import read_events, wait_event


def _enable(session, keys: Keys, watch: Trace, timeout: float = 5.0) -> bool:
    session.put(keys.state_command, encode(StateCommand(command="enable")), encoding=MSGPACK)
    return _wait_state(watch, "ENABLED", timeout)


def _wait_state(watch: Trace, state: str, timeout: float = 2.0) -> bool:
    """Until the motor service reports `state` (or the timeout)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        with watch.lock:
            st = watch.state
        if st is not None and st.state == state:
            return True
        time.sleep(0.01)
    return False


def estop_latency(running: Running, session, keys: Keys, trials: int = 50, stale_trials: int = 10) -> dict:
    """E-stop put -> quick stop written to every drive (the motor service's quick_stop log
    line, same clock: the broadcast's time when every drive read it back, else the line's),
    and encoder feed stopped (the encoder service frozen with SIGSTOP)
    -> quick stop, from the last sample the host saw."""
    import os
    import signal

    motor_log = Path(running.info["logs"]) / "motor.log"
    tr = Trace(session, keys)
    estop_ms, stale_ms = [], []
    try:
        for k in range(trials):
            if not _enable(session, keys, tr):
                continue
            before = len(read_events(motor_log, "quick_stop"))
            t_put = time.time()
            client.estop(session, keys, f"latency trial {k}")
            stop = wait_event(motor_log, "quick_stop", before)
            if stop is not None and stop.get("cause") == "ESTOP":  # the broadcast all read back, else the last write
                estop_ms.append(((stop.get("broadcast_ts") or stop["ts"]) - t_put) * 1e3)
            _wait_state(tr, "FAULT")  # the controller took it in: the next trial's ENABLED is fresh
        enc = running.info["pids"]["encoder"]
        for _ in range(stale_trials):
            time.sleep(0.3)
            if not _enable(session, keys, tr):
                continue
            before = len(read_events(motor_log, "quick_stop"))
            os.kill(enc, signal.SIGSTOP)
            try:
                stop = wait_event(motor_log, "quick_stop", before)
                with tr.lock:
                    last = tr.last_sample_wall
            finally:
                os.kill(enc, signal.SIGCONT)
            if last is not None and stop is not None and stop.get("cause") == "STALE_STATE":
                stale_ms.append((stop["ts"] - last) * 1e3)
    finally:
        tr.close()

    return {
        "estop_to_quick_stop_ms": percentiles(estop_ms, 2, with_max=True),
        "stale_encoder_to_quick_stop_ms": percentiles(stale_ms, 2, with_max=True),
        "targets_ms": {"estop": 20, "stale": 150},
    }


def _echo(cfg, key: str, reply_bytes: int, ready, stop) -> None:
    """The fabric's floor, a process of its own: a bare queryable on the stack's router, in
    client mode as the planner is, answering every query in its callback with reply_bytes
    bytes (a plan reply's size): no decoding, no hand-off to a worker, no planning."""
    session = client.open_session(cfg)
    try:
        blob = bytes(reply_bytes)
        qable = session.declare_queryable(key, lambda q: q.reply(q.key_expr, blob, encoding=MSGPACK), complete=True)
        ready.set()
        stop.wait(600)
        qable.undeclare()
    finally:
        session.close()


def _plan_rtt(session, keys: Keys, req: PlanRequestMsg) -> float | None:
    """One plan query's round trip (ms), None when no plan came back."""
    t0 = time.perf_counter()
    if isinstance(client.plan(session, keys, req, timeout=5), PlanReply):
        return (time.perf_counter() - t0) * 1e3
    return None


def _fabric_rtt(session, key: str, payload: bytes) -> float | None:
    """One round trip to the echo queryable (ms), None when it did not answer."""
    t0 = time.perf_counter()
    for r in session.get(key, payload=payload, encoding=MSGPACK, timeout=5, consolidation=zenoh.ConsolidationMode.NONE):
        if r.ok is not None:
            return (time.perf_counter() - t0) * 1e3
    return None


def latency(port: int = 17471, n: int = 200, estop_trials: int = 50) -> dict:
    """Plan-query round trip through the router, side by side with the fabric's floor (a bare
    queryable on the same router, queried in turn with the plan: same hops, same sizes),
    reset put -> first motor command, and the e-stop and stale-encoder stop latencies."""
    with (running := Running(port, start_deg=list(TABLE1_DEG[0]))) as session:
        return stack_latency(running, session, n, estop_trials)


def stack_latency(running: Running, session, n: int = 200, estop_trials: int = 50) -> dict:
    """latency() on a stack that runs already (its Running and a client session to it)."""
    import multiprocessing

    keys = Keys(running.cfg.dev)
    # Trial 1 has a direct reset path, so the round trip is mostly transport, not search.
    req = PlanRequestMsg(q0=np.radians(TABLE1_DEG[0]).tolist())
    first_reply = client.plan(session, keys, req, timeout=5)
    reply_bytes = len(encode(first_reply)) if isinstance(first_reply, PlanReply) else 400
    spawn = multiprocessing.get_context("spawn")
    ready, stop = spawn.Event(), spawn.Event()
    echo_key = f"{keys.base}/bench/echo"
    echo = spawn.Process(target=_echo, args=(running.cfg, echo_key, reply_bytes, ready, stop), daemon=True)
    echo.start()
    rtts: list[float] = []
    fabric: list[float] = []
    try:
        if not ready.wait(60):
            raise RuntimeError("the echo queryable did not start")
        payload = encode(req)
        _fabric_rtt(session, echo_key, payload)  # its route is set up before the first timed query
        probes = (
            (rtts, lambda: _plan_rtt(session, keys, req)),
            (fabric, lambda: _fabric_rtt(session, echo_key, payload)),
        )
        for k in range(n):  # in turn, each going first every other time: the same machine state for both
            for times, probe in probes if k % 2 == 0 else probes[::-1]:
                if (ms := probe()) is not None:
                    times.append(ms)
    finally:
        stop.set()
        echo.join(10)
        if echo.is_alive():
            echo.kill()
    st, t0, first = _reset_commands(session, keys)
    stops = estop_latency(running, session, keys, estop_trials, max(1, estop_trials // 5)) if estop_trials else {}
    return {
        **stops,
        "ok": bool(rtts) and st.phase == "done",
        "plan_rtt_ms": percentiles(rtts),
        # The same router and hops with nothing behind them, in turn with the plan queries.
        "fabric_rtt_ms": percentiles(fabric),
        "plan_over_fabric_p50_ms": (
            round(float(np.percentile(rtts, 50) - np.percentile(fabric, 50)), 3) if rtts and fabric else None
        ),
        "reset_to_motion_ms": None if "state_command" not in first else round((first["state_command"] - t0) * 1e3, 3),
        "reset_to_move_jp_ms": None if "move_jp" not in first else round((first["move_jp"] - t0) * 1e3, 3),
        "reset_phase": st.phase,
    }


def _reset_commands(session, keys: Keys) -> tuple:
    """One reset, and when its first state command and its move_jp went by on the bus:
    (final status, when it was put, {key: first seen})."""
    first: dict[str, float] = {}
    lock = threading.Lock()

    def seen(name):
        def cb(_sample) -> None:
            with lock:
                first.setdefault(name, time.monotonic())

        return cb

    subs = [
        session.declare_subscriber(keys.state_command, seen("state_command")),
        session.declare_subscriber(keys.move_jp, seen("move_jp")),
    ]
    tr = Trace(session, keys)
    try:
        time.sleep(0.3)
        st, t0, _ = reset(session, keys)
    finally:
        tr.close()
        for s in subs:
            s.undeclare()
    return st, t0, first
