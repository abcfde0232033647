"""Benchmarks of the running product: Ex3 (paper 2.5, Table 3) and latency.

Both start their own stack (router, simulated device, services) on 127.0.0.1, measure
through Zenoh as any client would, and stop it. Numbers go to JSON, nothing is asserted.
"""

from __future__ import annotations

import functools
import json
import math
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import msgpack
import numpy as np
import zenoh

from drivers.encoder_protocol import COUNTS_PER_REV
from planner.paper import Q_C_DEG, TABLE1_DEG, TABLE3
from schemas.messages import (
    MSGPACK,
    OperatingState,
    PlanReply,
    PlanRequestMsg,
    ResetStatus,
    StateCommand,
    decode,
    encode,
    mime_of,
)
from services import client
from services.config import load_config, with_endpoint
from services.keys import Keys
from services.log import read_events, wait_event
from services.stack import SERVICES


class Running:
    """`qspm up` as a child process for the duration of a `with` block; yields a client session.

    Ready when every service's liveliness token is up (services.client.wait_ready)."""

    def __init__(
        self,
        port: int,
        start_deg=None,
        record: Path | None = None,
        cli_args: list[str] | None = None,
        up_args: list[str] | None = None,
        insecure: bool = True,
    ) -> None:
        self.port = port
        self.insecure = insecure  # the benchmarks' and tests' own stacks talk plain TCP unless asked
        self.start_deg = start_deg
        self.record = record
        self.cli_args = cli_args or []  # before `up`, e.g. --geometry FILE
        self.up_args = up_args or []  # after `up`, e.g. --device FILE
        self.info: dict = {}

    def __enter__(self) -> zenoh.Session:
        import subprocess

        argv = [sys.executable, "-m", "qspm", "--quiet", *self.cli_args, "up", "--port", str(self.port), *self.up_args]
        argv += ["--insecure"] if self.insecure else []
        if self.start_deg is not None:
            argv += ["--start", *(str(x) for x in self.start_deg)]
        if self.record is not None:
            argv += ["--record", str(self.record)]
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.cfg = with_endpoint(load_config(), f"{'tcp' if self.insecure else 'tls'}/127.0.0.1:{self.port}")
        if not self.insecure:  # the client presents the router's certificate (all rights), as `qspm up` does
            self.cfg = replace(self.cfg, security=replace(self.cfg.security, principal="qspm-router"))
        self.keys = Keys(self.cfg.dev)
        t0 = time.monotonic()
        try:
            self.session = client.open_session(self.cfg, wait_s=60.0)
        except zenoh.ZError:
            self.proc.kill()
            raise RuntimeError(f"no router on port {self.port}: {self.proc.communicate(timeout=10)[0]}") from None
        left = max(1.0, 120 - (time.monotonic() - t0))
        up = client.wait_ready(self.session, self.keys, SERVICES, left, give_up=lambda: self.proc.poll() is not None)
        if not set(SERVICES) <= up:
            self.__exit__()
            raise RuntimeError(f"the stack did not come up: {self.output()}")
        # `qspm up` announces itself in one JSON line (router, pids, log folder) once all are up.
        for _ in range(20):  # before it, notices such as the --insecure warning
            line = self.proc.stdout.readline()
            if line.startswith("{"):
                self.info = json.loads(line)
                break
        if not self.info:
            self.__exit__()
            raise RuntimeError(f"qspm up did not announce itself: {self.output()}")
        return self.session

    def output(self) -> str:
        """What `qspm up` printed (after it ended)."""
        return self.proc.stdout.read() if self.proc.poll() is not None and self.proc.stdout else ""

    def __exit__(self, *exc) -> None:
        import signal
        import subprocess

        self.session.close()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)


class Trace:
    """Encoder samples (t, q, theta2c), reset statuses and the latest motor state, as they arrive."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.lock = threading.Lock()
        self.samples: list[tuple[float, list[float], float, int]] = []  # (arrival, q, theta2c, encoder seq)
        self.last_sample_wall: float | None = None  # time.time() of the latest sample (log time stamps' clock)
        self.state: OperatingState | None = None
        self.tube_radius: dict[str, float] = {}
        self.tube_from: dict[str, float] = {}
        self.poses: list[tuple[float, list[float]]] = []
        self.status: dict[str, list[ResetStatus]] = {}
        self.subs = [
            session.declare_subscriber(keys.encoders_js, self._js),
            session.declare_subscriber(keys.arm_cp, self._cp),
            session.declare_subscriber(keys.reset_status, self._st),
            session.declare_subscriber(keys.operating_state, self._op),
        ]
        time.sleep(0.3)

    def _js(self, s) -> None:
        m = msgpack.unpackb(s.payload.to_bytes())
        with self.lock:
            self.samples.append((time.monotonic(), m["q"], m["theta2c"], m["seq"]))
            self.last_sample_wall = time.time()

    def _op(self, s) -> None:
        st = decode(s.payload.to_bytes(), OperatingState, mime_of(s.encoding))
        with self.lock:
            self.state = st
            if st.move_id is not None and st.tube_radius is not None:
                self.tube_radius[st.move_id] = st.tube_radius  # the tube certified around that move
                self.tube_from[st.move_id] = st.tube_from or 0.0  # and where it begins

    def _cp(self, s) -> None:
        m = msgpack.unpackb(s.payload.to_bytes())
        with self.lock:
            self.poses.append((time.monotonic(), m["zxz"]))

    def _st(self, s) -> None:
        st = decode(s.payload.to_bytes(), ResetStatus, mime_of(s.encoding))
        with self.lock:
            self.status.setdefault(st.request_id, []).append(st)

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()

    def wait(self, rid: str, phases=("done", "failed", "aborted"), timeout: float = 200) -> ResetStatus:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            with self.lock:
                for st in self.status.get(rid, []):
                    if st.phase in phases:
                        return st
            time.sleep(0.02)
        raise TimeoutError(f"reset {rid}: no {phases}")


def reset(session, keys, target=None, strategy="paper", timeout: float = 200, metric="time"):
    """One reset through the client; (final status, monotonic time of the request, motion
    seconds from the `moving` status to the `done` one or None)."""
    outcome = client.reset_and_wait(session, keys, target, strategy, timeout, metric=metric)
    if outcome.final is None or outcome.final.phase not in client.TERMINAL:
        raise TimeoutError(f"reset {outcome.request_id}: no outcome in {timeout} s")
    moving = [s.stamp for s in outcome.statuses if s.phase == "moving"]
    motion = outcome.final.stamp - moving[0] if moving and outcome.final.phase == "done" else None
    return outcome.final, outcome.put_at, motion


def settling(t: np.ndarray, q: np.ndarray, q0: float, qf: float, band: float = 0.05) -> float:
    """Time after which q stays within band * |travel| of the final value (5 % settling)."""
    tol = band * max(abs(qf - q0), 1e-9)
    outside = np.flatnonzero(np.abs(q - qf) > tol)
    return float(
        t[outside[-1] + 1] if len(outside) and outside[-1] + 1 < len(t) else (t[0] if not len(outside) else t[-1])
    )


ENCODER_STEP = 2 * math.pi / COUNTS_PER_REV  # rad, the joint encoders' step
AT_REST_BEFORE_S = 0.25  # ex3's traces start this long before the reset request (the device at rest)


def ex3(
    port: int = 17470,
    hold_s: float = 1.0,
    out: Path | None = None,
    strategies=("paper", "synchronized"),
    ptp: int = 0,
    seed: int = 0,
    trials: int = len(TABLE1_DEG),
) -> dict:
    """Table 1 resets with each strategy on a stack of its own: Table 3's columns per trial
    (the first `trials` points), and how smooth each motion was; then `ptp` random
    point-to-point moves per strategy."""
    rows, traces = [], []
    with Running(port, start_deg=list(TABLE1_DEG[0])) as session:
        keys = Keys(load_config().dev)
        tr = Trace(session, keys)
        try:
            for strategy in strategies:
                for k, point in enumerate(TABLE1_DEG[:trials], start=1):
                    row, trace = _trial(session, keys, tr, k, point, strategy, hold_s)
                    rows.append(row)
                    if trace is not None:
                        traces.append(trace)
            rng = np.random.default_rng(seed)
            targets = [Q_C_DEG + rng.uniform(-20.0, 20.0, 3) for _ in range(ptp)]
            for strategy in strategies:
                for n, target in enumerate(targets, start=1):
                    rows.append(_ptp(session, keys, tr, n, target, strategy, hold_s))
        finally:
            tr.close()
    from qspm.bench.motion import FILTER_ORDER, FILTER_WINDOW_S, filter_floor

    report = {
        "ok": all(r.get("ok") for r in rows if r["kind"] == "trial"),
        "rows": rows,
        "summary": _summary([r for r in rows if r["kind"] == "trial"], strategies),
        "motion": _motion_summary(rows, strategies),
        "filter": {
            "what": "Savitzky-Golay on the 200 Hz encoder feed, by encoder sample number",
            "window_s": FILTER_WINDOW_S,
            "order": FILTER_ORDER,
            "floor_peak_jerk_deg_s3": filter_floor(),
        },
        "paper_avg": TABLE3["avg"],
    }
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "bench-ex3.json").write_text(json.dumps(report, indent=2))
        report["files"] = [str(out / "bench-ex3.json"), str(_figure(traces, out))]
        if len(strategies) > 1 and traces:
            from qspm.bench.plots import motion_figure

            report["files"].append(str(motion_figure(traces, out / "bench-ex3-motion.png")))
    return report


def _trial(session, keys: Keys, tr: Trace, k: int, point, strategy: str, hold_s: float) -> tuple[dict, dict | None]:
    """Move to Table 1 point k (synchronized PTP), reset from there, measure settling/residual."""
    print(f"ex3: trial {k}, {strategy}: moving to the start point", file=sys.stderr, flush=True)
    st, _, _ = reset(session, keys, target=np.radians(point).tolist(), strategy="synchronized")
    if st.phase != "done":
        return {
            "kind": "trial",
            "trial": k,
            "strategy": strategy,
            "ok": False,
            "error": st.error.code if st.error else st.phase,
        }, None
    time.sleep(0.3)
    print(f"ex3: trial {k}, {strategy}: reset", file=sys.stderr, flush=True)
    st, t0, motion_s = reset(session, keys, strategy=strategy)
    time.sleep(hold_s)
    with tr.lock:  # from a little before the request: the filter's ends fall on the device at rest
        samples = [s for s in tr.samples if s[0] >= t0 - AT_REST_BEFORE_S]
        poses = [p for p in tr.poses if p[0] >= t0]
        lead_in = np.array([s[1] for s in samples if s[0] < t0])
    t = np.array([s[0] - t0 for s in samples])
    q = np.degrees(np.array([s[1] for s in samples]))
    ts = [settling(t, q[:, j], point[j], Q_C_DEG[j]) for j in range(3)]
    resid = [float(np.mean(q[t >= ts[j], j] - Q_C_DEG[j])) for j in range(3)]
    row = {
        "kind": "trial",
        "trial": k,
        "strategy": strategy,
        "ok": st.phase == "done",
        "error": None if st.error is None else {"code": st.error.code, "message": st.error.message},
        "morphology": st.morphology,
        "duration_s": None if st.duration_s is None else round(st.duration_s, 3),
        "settling_s": [round(x, 3) for x in ts],
        "residual_deg": [round(x, 4) for x in resid],
        "motion_s": None if motion_s is None else round(motion_s, 3),
        **_time_bound(np.radians(point), st.path),
        **_motion_of(samples, st),
        "executed_strategy": st.strategy,
        "notice": st.notice,
        "tube_deviation_deg": None if st.tube_deviation is None else round(math.degrees(st.tube_deviation), 4),
        "at_rest_before": _at_rest(lead_in),
        "paper": TABLE3[k],
    }
    if row["motion_s"] is not None and row["bound_s"]:
        row["ratio_to_bound"] = round(row["motion_s"] / row["bound_s"], 4)
        row["ratio_to_bound_plus_ramps"] = round(row["motion_s"] / (row["bound_s"] + row["ramps_s"]), 4)
        # Stricter: as if the path were one segment (its via points' ramps counted as overhead).
        row["ratio_to_bound_plus_one_ramp"] = round(row["motion_s"] / (row["bound_s"] + row["one_ramp_s"]), 4)
    trace = {
        "trial": k,
        "strategy": strategy,
        "t": t,
        "q": q,
        "seq": np.array([s[3] for s in samples]),
        "theta2c": np.degrees(np.array([s[2] for s in samples])),
        "path": np.degrees(st.path) if st.path else None,
        "poses": poses,
        "t0": t0,
    }
    return row, trace


def _ptp(session, keys: Keys, tr: Trace, n: int, target_deg, strategy: str, hold_s: float) -> dict:
    """One point-to-point move from Q_C (a reset first, synchronized) to a random target."""
    print(f"ex3: ptp {n}, {strategy}", file=sys.stderr, flush=True)
    st, _, _ = reset(session, keys, strategy="synchronized")
    row = {"kind": "ptp", "move": n, "strategy": strategy, "target_deg": np.round(target_deg, 3).tolist()}
    if st.phase != "done":
        return {**row, "ok": False, "error": st.error.code if st.error else st.phase}
    # at rest for the trace's lead-in: without this wait the trace began with the end of the
    # synchronized reset to Q_C, whose ramp then counted in every strategy's figures
    time.sleep(AT_REST_BEFORE_S + 0.1)
    st, t0, motion_s = reset(session, keys, target=np.radians(target_deg).tolist(), strategy=strategy)
    time.sleep(hold_s)
    with tr.lock:
        samples = [s for s in tr.samples if s[0] >= t0 - AT_REST_BEFORE_S]
        lead_in = np.array([s[1] for s in samples if s[0] < t0])
    if st.phase != "done":  # a target the planner refuses (near or outside A3) is no motion to measure
        return {**row, "ok": False, "error": st.error.code if st.error else st.phase}
    from planner.planners.base import linf_length

    _, v, _ = _bound_field()
    bound = linf_length(np.radians([Q_C_DEG, target_deg])) / v
    return {
        **row,
        "ok": True,
        "motion_s": None if motion_s is None else round(motion_s, 3),
        "bound_s": round(bound, 3),
        "ratio_to_bound": None if motion_s is None else round(motion_s / bound, 4),
        **_motion_of(samples, st),
        "executed_strategy": st.strategy,
        "tube_deviation_deg": None if st.tube_deviation is None else round(math.degrees(st.tube_deviation), 4),
        "at_rest_before": _at_rest(lead_in),
    }


def _at_rest(lead_in: np.ndarray) -> bool:
    """Whether the trace's lead-in (the samples before the request) shows the device at rest:
    no joint moving by more than an encoder step."""
    return bool(len(lead_in)) and float(np.max(np.ptp(lead_in, axis=0))) <= ENCODER_STEP + 1e-12


def _motion_of(samples: list, st: ResetStatus) -> dict:
    """The measured motion's smoothness and final error: the encoder feed from the move's
    first sample to its last plus the hold (qspm.bench.motion)."""
    from qspm.bench.motion import smoothness

    if len(samples) < 80 or st.phase != "done":
        return {}
    seq = np.unwrap(np.array([s[3] for s in samples], dtype=float), period=2**32)
    q = np.array([s[1] for s in samples])
    out = smoothness(seq, q)
    final = None if st.final_error is None else float(np.max(np.abs(st.final_error)))
    out["final_error_deg"] = None if final is None else round(math.degrees(final), 4)
    out["final_within_one_step"] = None if final is None else bool(final <= ENCODER_STEP + 1e-12)
    return out


def _motion_summary(rows: list[dict], strategies) -> dict:
    """Per strategy and kind: medians and worst of the motion figures; peak jerk against
    synchronized's (median of the per-move ratios over the moves both ran)."""
    out = {}
    for kind in ("trial", "ptp"):
        by = {
            s: {_key(r): r for r in rows if r["kind"] == kind and r["strategy"] == s and r.get("ok")}
            for s in strategies
        }
        for s in strategies:
            ok = list(by[s].values())
            if not ok:
                continue

            def col(name, rs=ok):
                return [r[name] for r in rs if r.get(name) is not None]

            entry = {"moves": len(ok), "at_rest_before": sum(bool(x) for x in col("at_rest_before"))}
            for name in ("ratio_to_bound", "peak_jerk_deg_s3", "rms_jerk_deg_s3", "peak_accel_deg_s2"):
                if vals := col(name):
                    entry[name] = {"p50": round(float(np.median(vals)), 4), "max": round(float(np.max(vals)), 4)}
            if vals := col("tube_deviation_deg"):
                entry["tube_deviation_deg_max"] = round(float(np.max(vals)), 4)
            if vals := col("final_error_deg"):
                entry["final_error_deg_max"] = round(float(np.max(vals)), 4)
                entry["final_within_one_step"] = sum(bool(x) for x in col("final_within_one_step"))
            if s != "synchronized" and "synchronized" in by:
                pairs = [
                    r["peak_jerk_deg_s3"] / by["synchronized"][k]["peak_jerk_deg_s3"]
                    for k, r in by[s].items()
                    if k in by["synchronized"]
                    and r.get("peak_jerk_deg_s3")
                    and by["synchronized"][k].get("peak_jerk_deg_s3")
                ]
                if pairs:
                    entry["peak_jerk_over_synchronized_p50"] = round(float(np.median(pairs)), 3)
                    entry["peak_jerk_over_synchronized_max"] = round(float(np.max(pairs)), 3)
            out.setdefault(kind, {})[s] = entry
    return out


def _key(row: dict) -> int:
    return row["trial"] if row["kind"] == "trial" else row["move"]


@functools.cache
def _bound_field():
    """(the plain 26-connected time field to Q_C, joint speed limit, joint accel limit),
    loaded once per benchmark process."""
    from drivers.config import load_device
    from drivers.sc040b import table_a3_limits
    from planner.aspect import load_or_build
    from planner.geometry import load_geometry
    from planner.planners.timefield import TimeField
    from planner.validity import ValidityChecker

    geometry = load_geometry()
    aspect, _ = load_or_build(ValidityChecker(geometry))
    motors = load_device().motors
    lim = table_a3_limits(motors)
    field = TimeField.load_or_build(aspect, geometry, geometry.q_home, corners=False)
    return field, lim.joint_speed(motors.gear_ratio), lim.joint_accel(motors.gear_ratio)


def _time_bound(q_start: np.ndarray, path) -> dict:
    """The least motion time from q_start to Q_C inside A3 (the time field's, at the joint
    speed limit), the ramps the path's segments need (one v/a each), and the path's own
    L-inf travel time."""
    from planner.planners.base import linf_length

    field, v, a = _bound_field()
    bound = field.bound_rad(q_start)
    segments = 0 if path is None else len(path) - 1
    travel = None if path is None else linf_length(path)
    return {
        "bound_s": None if bound is None else round(bound / v, 3),
        "ramps_s": round(segments * v / a, 3),
        "one_ramp_s": round(v / a, 3),
        "path_linf_s": None if travel is None else round(travel / v, 3),
    }


def _summary(rows: list[dict], strategies) -> dict:
    summary = {}
    for strategy in strategies:
        ok = [r for r in rows if r["strategy"] == strategy and r.get("ok")]
        if ok:
            summary[strategy] = {
                "settling_s_avg": np.round(np.mean([r["settling_s"] for r in ok], axis=0), 3).tolist(),
                "residual_deg_avg": np.round(np.mean([r["residual_deg"] for r in ok], axis=0), 4).tolist(),
                "abs_residual_deg_avg": np.round(np.mean(np.abs([r["residual_deg"] for r in ok]), axis=0), 4).tolist(),
            }
    return summary


def _figure(traces: list[dict], out: Path) -> Path:
    """Like the paper's Fig. 10: Q~ measured (solid) against the reference waypoints (dashed), and P_r."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from planner.geometry import load_geometry
    from planner.rotations import wrap_pi

    centre = load_geometry().workspace_centre
    strategies = sorted({tr["strategy"] for tr in traces})
    fig, axes = plt.subplots(2 * len(strategies), 4, figsize=(16, 5 * len(strategies)), squeeze=False)
    names = ["θ1A", "θ1B", "θ1C", "θ2C"]
    for si, strategy in enumerate(strategies):
        for tr in [x for x in traces if x["strategy"] == strategy]:
            k = tr["trial"] - 1
            ax = axes[2 * si, k]
            for j in range(3):
                ax.plot(tr["t"], tr["q"][:, j], label=names[j])
                if tr["path"] is not None:
                    ax.hlines(tr["path"][1:, j], 0, tr["t"][-1], linestyles="dashed", colors=f"C{j}", linewidth=0.8)
            ax.plot(tr["t"], tr["theta2c"], label=names[3], color="C3")
            ax.set_title(f"trial {k + 1}, {strategy}: Q̃ [°]")
            ax.set_xlabel("t [s]")
            ax = axes[2 * si + 1, k]
            if tr["poses"]:
                tp = np.array([p[0] - tr["t0"] for p in tr["poses"]])
                pr = np.degrees(wrap_pi(np.array([p[1] for p in tr["poses"]]) - centre))
                for j, n in enumerate(["ψr", "θr", "φr"]):
                    ax.plot(tp, pr[:, j], label=n)
            ax.set_title(f"trial {k + 1}, {strategy}: P_r [°]")
            ax.set_xlabel("t [s]")
        axes[2 * si, 0].legend(fontsize=8)
        axes[2 * si + 1, 0].legend(fontsize=8)
    fig.tight_layout()
    path = out / "bench-ex3.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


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
        "estop_to_quick_stop_ms": _percentiles(estop_ms, 2, with_max=True),
        "stale_encoder_to_quick_stop_ms": _percentiles(stale_ms, 2, with_max=True),
        "targets_ms": {"estop": 20, "stale": 150},
    }


def _percentiles(x: list[float], digits: int = 3, with_max: bool = False) -> dict:
    """n, p50 and p99 (and the largest) of a list of times, rounded; {"n": 0} when empty."""
    if not x:
        return {"n": 0}
    out = {
        "n": len(x),
        "p50": round(float(np.percentile(x, 50)), digits),
        "p99": round(float(np.percentile(x, 99)), digits),
    }
    if with_max:
        out["max"] = round(max(x), digits)
    return out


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
    stops = estop_latency(running, session, keys, estop_trials, max(1, estop_trials // 5)) if estop_trials else {}
    return {
        **stops,
        "ok": bool(rtts) and st.phase == "done",
        "plan_rtt_ms": _percentiles(rtts),
        # The same router and hops with nothing behind them, in turn with the plan queries.
        "fabric_rtt_ms": _percentiles(fabric),
        "plan_over_fabric_p50_ms": (
            round(float(np.percentile(rtts, 50) - np.percentile(fabric, 50)), 3) if rtts and fabric else None
        ),
        "reset_to_motion_ms": None if "state_command" not in first else round((first["state_command"] - t0) * 1e3, 3),
        "reset_to_move_jp_ms": None if "move_jp" not in first else round((first["move_jp"] - t0) * 1e3, 3),
        "reset_phase": st.phase,
    }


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
        "latency_ms": {"p50": round(float(np.percentile(lat, 50)), 2), "p99": round(float(np.percentile(lat, 99)), 2)}
        if lat
        else None,
        "per_replica": dict(sorted(pool.answered.items())),
        "spread": "one replica per query, in turn (PlannerPool over the replicas' liveliness tokens)",
    }
