"""A flood of valid reset requests from one client while a reset runs, watched from another
client: what the orchestrator answered, dropped or did not publish, the motor state's delay,
the delivery of motor commands and an e-stop's latency meanwhile."""

from __future__ import annotations

import contextlib
import math
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from planner.paper import TABLE1_DEG
from qspm.fuzz.memory import rss_all
from schemas.messages import (
    MSGPACK,
    OperatingState,
    ResetRequest,
    ResetStatus,
    decode,
    encode,
    mime_of,
)
from services import client
from services.keys import Keys
from services.log import read_events, wait_event


def _burst(cfg, n: int, ready, go, done) -> None:
    """The flooding client, a process of its own: n valid reset requests, sent as fast as the
    session takes them once `go` is set. (A thread beside the probe would share its GIL: a
    put loop holding it delays the probe's own e-stop put and its state callbacks, and the
    measurement would be of the probe, not of the stack.)"""
    keys = Keys(cfg.dev)
    session = client.open_session(cfg)
    try:
        payloads = [encode(ResetRequest(request_id=f"flood-{i}")) for i in range(n)]
        ready.set()
        if not go.wait(60):
            return
        for p in payloads:  # BLOCK: every request reaches the router (DROP, the default, sheds a burst at the sender)
            session.put(keys.reset, p, encoding=MSGPACK, congestion_control=zenoh.CongestionControl.BLOCK)
        done.set()
    finally:
        session.close()


COMMAND_PROBES = 5  # motor commands sent (and refused) while a flood lasts, 5 ms apart


class _Watch:
    """What the probe client sees of the stack while the flood lasts: every reset's phases,
    and when each motor state arrived and was stamped."""

    def __init__(self, probe: zenoh.Session, keys: Keys) -> None:
        self.lock = threading.Lock()
        self.moving = threading.Event()  # the main reset's move runs
        self.statuses: dict[str, list[str]] = {}
        self.state_times: list[float] = []  # when the probe got each motor state
        self.state_stamps: list[float] = []  # when the motor service stamped it
        self.subs = [
            probe.declare_subscriber(keys.reset_status, self._on_status),
            probe.declare_subscriber(keys.operating_state, self._on_state),
        ]

    def _on_status(self, sample: zenoh.Sample) -> None:
        st = decode(sample.payload.to_bytes(), ResetStatus, mime_of(sample.encoding))
        with self.lock:
            self.statuses.setdefault(st.request_id, []).append(
                st.phase if st.error is None else f"{st.phase}:{st.error.code}"
            )

    def _on_state(self, sample: zenoh.Sample) -> None:
        msg = decode(sample.payload.to_bytes(), OperatingState, mime_of(sample.encoding))
        with self.lock:
            self.state_times.append(time.monotonic())
            self.state_stamps.append(msg.stamp)  # the motor service's monotonic clock: the same as ours
            if msg.is_busy and msg.move_id == "flood-main":
                self.moving.set()

    def window(self, burst_t0: float, burst_s: float) -> dict:
        """The states from the last one before the burst to a second after it (so a gap
        across its start counts), and the half second before it, apart."""
        with self.lock:
            times, stamps = self.state_times, self.state_stamps
            first = max([k for k, t in enumerate(times) if t < burst_t0], default=0)
            keep = [k for k, t in enumerate(times) if k >= first and t <= burst_t0 + burst_s + 1.0]
            return {
                "statuses": dict(self.statuses),
                "times": [times[k] for k in keep],
                "stamps": np.array([stamps[k] for k in keep]),
                "before": [t for t in times[: first + 1] if t >= burst_t0 - 0.5],
            }

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def _counts(log_dir: Path, refused_before: int, command_puts: list[float]) -> dict:
    """What the logs say of the flood: the orchestrator's counters, the motor's refusals of
    the probe's commands (timed only when every one was logged: the motor logs its first
    100 refusals one by one, then every 100th), the router's rate limit on the reset key."""
    orch, motor_log = log_dir / "orchestrator.log", log_dir / "motor.log"
    busy_log = read_events(orch, "reset_busy")
    heard = [
        e for e in read_events(motor_log, "refused")[refused_before:] if str(e.get("key", "")).endswith("/move_jp")
    ]
    limited = read_events(log_dir / "router.log", "rate_limited")  # the first of a kind alone, then counts
    return {
        "dropped": max([e.get("dropped_total", 0) for e in read_events(orch, "dropped")], default=0),
        "busy_counted": max([e.get("busy_total", 0) for e in busy_log], default=0),
        "holdoff": max([e.get("holdoff_total", 0) for e in busy_log], default=0),
        "unpublished": max([e.get("unpublished_total", 0) for e in busy_log], default=0),
        "voided": sum(e.get("reset_requests", 0) for e in read_events(orch, "superseded")),
        "command_ms": [(e["ts"] - t) * 1e3 for e, t in zip(heard, command_puts)]
        if len(heard) == len(command_puts)
        else [],
        "rate_limited": sum(e.get("count", 1) for e in limited if str(e.get("key", "")).endswith("/reset")),
        # the orchestrator's admission (services/admission.py; logged every 100th: a lower bound)
        "admission": max([e.get("refused_total", 0) for e in read_events(orch, "rate_limited")], default=0),
    }


def flood(
    cfg,
    probe: zenoh.Session,
    keys: Keys,
    log_dir: Path,
    n: int = 10_000,
    pids: dict[str, int] | None = None,
    estop: bool = True,
    strategy: str = "paper",
) -> dict:
    """A burst of n valid reset requests from one client (a process of its own, from `cfg`) while
    a reset runs (with `strategy`), and, from another client (`probe`, as a surgeon's console
    would be), the motor's 20 Hz state watched and an e-stop sent while the burst is delivered:
    how many requests got BUSY, how many the orchestrator dropped or did not publish (its
    counters), the motor state's largest delay beyond its period, the delivery of motor commands
    sent during the burst (move_jp the motor refuses, so nothing moves), the e-stop's latency
    (put -> quick stop on every drive), and every service's memory before and after."""
    watch = _Watch(probe, keys)
    motor_log = log_dir / "motor.log"
    try:
        with _flooding_client(cfg, n) as (go, sent):
            time.sleep(0.5)
            before = rss_all(pids)
            _start_main_reset(probe, keys, strategy)
            # The burst goes once the motor service's own state says the move runs: its start
            # (the drives enabled, the first segment written: tens of ms of Modbus exchanges on
            # the control thread, with or without a flood) is then behind, and reported apart.
            watch.moving.wait(10)
            stops_before = len(read_events(motor_log, "quick_stop"))
            burst_t0 = time.monotonic()
            go.set()
            time.sleep(0.02)  # the burst is on its way: the e-stop goes in the middle of it
            refused_before = len(read_events(motor_log, "refused"))
            command_puts = _command_probes(probe, keys)
            t_put, t_put_mono = time.time(), time.monotonic()
            estop_during_burst = not sent.is_set()
            if estop:  # (without: the motor state's gaps are the flood's alone, not the e-stop's read-back too)
                client.estop(probe, keys, "during the flood")
            sent.wait(60)
            burst_s = time.monotonic() - burst_t0
        stop = wait_event(motor_log, "quick_stop", stops_before, timeout=3.0) if estop else None
        time.sleep(3.0)  # the orchestrator works through what it queued
        after = rss_all(pids)
        time.sleep(0.5)
        counts = _counts(log_dir, refused_before, command_puts)
        seen = watch.window(burst_t0, burst_s)
    finally:
        watch.close()
    return {
        "requests": n,
        "burst_s": round(burst_s, 3),
        **_accounting(n, seen["statuses"], counts),
        **_motor_state(seen, t_put_mono),
        "main_move_seen_before_burst": watch.moving.is_set(),
        **_delivery(counts["command_ms"], len(command_puts), stop, t_put),
        "estop_sent_during_burst": estop_during_burst,
        "target_ms": 20,
        "rss_kib_before": before,
        "rss_kib_after": after,
    }


def _start_main_reset(probe: zenoh.Session, keys: Keys, strategy: str) -> None:
    """The reset the burst meets: a PTP move of several seconds from trial 1."""
    target = np.radians(TABLE1_DEG[1]).tolist()
    probe.put(
        keys.reset, encode(ResetRequest(request_id="flood-main", target=target, strategy=strategy)), encoding=MSGPACK
    )


@contextlib.contextmanager
def _flooding_client(cfg, n: int):
    """The flooding client started and ready: (go, sent), the events that start its burst
    and say it was all put; stopped on the way out (a sender still waiting ends)."""
    import multiprocessing

    spawn = multiprocessing.get_context("spawn")
    ready, go, sent = spawn.Event(), spawn.Event(), spawn.Event()
    sender = spawn.Process(target=_burst, args=(cfg, n, ready, go, sent), daemon=True)
    sender.start()
    try:
        if not ready.wait(60):
            raise RuntimeError("the flooding client did not start")
        yield go, sent
    finally:
        go.set()
        sender.join(30)
        if sender.is_alive():
            sender.kill()


def _command_probes(probe: zenoh.Session, keys: Keys) -> list[float]:
    """Motor commands while the burst lasts: a few move_jp the motor service refuses on
    arrival (0xc1 is never MessagePack, so nothing can move) and logs with the time it had
    them; when each was put."""
    puts = []
    for _ in range(COMMAND_PROBES):
        puts.append(time.time())
        probe.put(keys.move_jp, b"\xc1", encoding=MSGPACK)
        time.sleep(0.005)
    return puts


def _accounting(n: int, st: dict[str, list[str]], c: dict) -> dict:
    """Where each of the n requests went."""
    busy = sum(1 for k, v in st.items() if k.startswith("flood-") and k != "flood-main" and any("BUSY" in p for p in v))
    return {
        "main_reset": st.get("flood-main"),
        "busy_statuses_heard": busy,
        "orchestrator_busy_total": c["busy_counted"],  # logged every 100th: a lower bound
        "busy_unpublished": c["unpublished"],  # beyond 50 BUSY answers a second, counted instead
        "voided_by_the_estop": c["voided"],
        "refused_in_the_estop_holdoff": c["holdoff"],  # logged every 100th: a lower bound
        "others_ran": sum(1 for k, v in st.items() if k.startswith("flood-") and k != "flood-main" and "moving" in v),
        "orchestrator_dropped": c["dropped"],
        "rate_limited_at_router": c["rate_limited"],  # the optional guard at the router's ingress (router.log)
        "rate_limited_by_admission": c["admission"],  # over the client's bucket, answered RATE_LIMITED
        "rate_limited_answers_heard": sum(
            1 for k, v in st.items() if k.startswith("flood-") and any("RATE_LIMITED" in p for p in v)
        ),
        "unaccounted": n
        - c["admission"]
        - max(busy, c["busy_counted"])
        - c["holdoff"]
        - c["dropped"]
        - c["voided"]
        - c["rate_limited"],  # up to 200 from the logging steps
    }


def _motor_state(seen: dict, t_put_mono: float) -> dict:
    """The motor state's gaps while the burst lasted, and before it."""
    window, stamps = seen["times"], seen["stamps"]
    gaps = np.diff(window) * 1e3 if len(window) > 1 else np.array([math.nan])
    gaps_before = np.diff(seen["before"]) * 1e3 if len(seen["before"]) > 1 else np.array([math.nan])
    return {
        "motor_state_gap_ms": {"p50": round(float(np.percentile(gaps, 50)), 1), "max": round(float(gaps.max()), 1)},
        "motor_state_delay_ms": round(max(0.0, float(gaps.max()) - 1e3 / 20), 1),
        # the half second before the burst: the reset's start (the drives enabled, the move's
        # first segment written), no flood yet
        "motor_state_gap_before_burst_max_ms": round(float(gaps_before.max()), 1),
        # The same gap split: between the motor service's own stamps (how late it published)
        # and from stamp to arrival (how long the fabric and the probe took).
        "motor_state_stamp_gap_max_ms": round(float(np.diff(stamps).max()) * 1e3, 1) if len(stamps) > 1 else None,
        "motor_state_transit_max_ms": round(float((np.array(window) - stamps).max()) * 1e3, 1) if len(stamps) else None,
        # where the largest gap ended, from the e-stop's put (negative: before it)
        "motor_state_gap_end_after_estop_ms": round((window[int(np.argmax(gaps)) + 1] - t_put_mono) * 1e3, 1)
        if len(window) > 1
        else None,
    }


def _delivery(command_ms: list[float], sent: int, stop: dict | None, t_put: float) -> dict:
    """Motor commands' and the e-stop's delivery during the burst."""
    estop_ms = None if stop is None else ((stop.get("broadcast_ts") or stop["ts"]) - t_put) * 1e3
    return {
        # put -> the motor service's callback, for motor commands sent during the burst
        "command_delivery_ms": {
            "sent": sent,
            "heard": len(command_ms),
            "p50": round(float(np.median(command_ms)), 2) if command_ms else None,
            "max": round(max(command_ms), 2) if command_ms else None,
        },
        "estop_to_quick_stop_ms": None if estop_ms is None else round(estop_ms, 2),
        # of which the fabric: the put until the motor service's e-stop callback had it
        "estop_delivery_ms": None
        if stop is None or stop.get("received_ts") is None
        else round((stop["received_ts"] - t_put) * 1e3, 2),
        # and the wait for the Modbus line: the control loop's exchange in flight at the time
        # (its answer late from the simulated drives' pseudo-terminal under the flood)
        "estop_line_wait_ms": None
        if stop is None or stop.get("line_ts") is None or stop.get("called_ts") is None
        else round((stop["line_ts"] - stop["called_ts"]) * 1e3, 2),
    }
