"""Ex3 (paper 2.5, Table 3): the Table 1 resets and PTP moves on the running stack, per
execution strategy, with their motion times against the time bound and their traces.
Numbers go to JSON, nothing is asserted."""

from __future__ import annotations

import functools
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from drivers.encoder_protocol import COUNTS_PER_REV
from planner.paper import Q_C_DEG, TABLE1_DEG, TABLE3
from qspm.harness import Running, Trace, reset
from schemas.messages import (
    ResetStatus,
)
from services.config import load_config
from services.keys import Keys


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
