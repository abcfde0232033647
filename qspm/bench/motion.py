"""How smooth a measured motion is: acceleration and jerk from the 200 Hz encoder feed.

The feed is quantised (12-bit joint encoders: 0.088 deg a step), so its third derivative
needs a wide filter: a Savitzky-Golay fit of cubics over FILTER_WINDOW_S, on the samples
put on a uniform grid by their encoder-sample numbers (the board's clock, not when they
arrived). The same filter on every strategy's trace, so the figures compare; its own floor
(what it reads off a quantised motion of bounded jerk) is stated with them.
"""

from __future__ import annotations

import math

import numpy as np

FEED_HZ = 200.0
FILTER_WINDOW_S = 0.3
FILTER_ORDER = 3


def derivatives(seq: np.ndarray, q: np.ndarray, hz: float = FEED_HZ, window_s: float = FILTER_WINDOW_S) -> dict:
    """Position, velocity, acceleration and jerk (rad, s) of the samples `q` (N, 3) taken at
    encoder sample numbers `seq`, on the uniform grid of those numbers (lost samples
    interpolated), by one Savitzky-Golay filter."""
    from scipy.signal import savgol_filter

    seq = np.asarray(seq, dtype=float)
    q = np.asarray(q, dtype=float)
    grid = np.arange(seq[0], seq[-1] + 1)
    qu = np.column_stack([np.interp(grid, seq, q[:, j]) for j in range(q.shape[1])])
    n = int(round(window_s * hz)) | 1
    if len(grid) < n:
        raise ValueError(f"a trace of {len(grid)} samples is shorter than the filter's {n}")
    dt = 1.0 / hz
    out = {"t": (grid - grid[0]) * dt, "q": qu}
    for name, order in (("v", 1), ("a", 2), ("j", 3)):
        out[name] = savgol_filter(qu, n, FILTER_ORDER, deriv=order, delta=dt, axis=0)
    return out


def smoothness(seq: np.ndarray, q: np.ndarray, span: tuple[float, float] | None = None) -> dict:
    """Peak and RMS jerk and peak acceleration (deg/s^3, deg/s^2; the largest joint's) over
    `span` (s from the first sample; the whole trace if None)."""
    d = derivatives(seq, q)
    keep = np.ones(len(d["t"]), dtype=bool) if span is None else (d["t"] >= span[0]) & (d["t"] <= span[1])
    j, a = np.degrees(d["j"][keep]), np.degrees(d["a"][keep])
    return {
        "peak_jerk_deg_s3": round(float(np.max(np.abs(j))), 1),
        "rms_jerk_deg_s3": round(float(np.sqrt(np.mean(np.sum(j * j, axis=1)))), 1),
        "peak_accel_deg_s2": round(float(np.max(np.abs(a))), 2),
    }


def filter_floor(speed_deg_s: float = 6.9, seconds: float = 3.0, step_deg: float = 360 / 4096) -> float:
    """What the filter reads as peak jerk off a joint at constant speed (true jerk zero),
    sampled at the feed's rate and step: the quantisation's own share of every figure."""
    t = np.arange(0.0, seconds, 1 / FEED_HZ)
    pos = np.round(t * speed_deg_s / step_deg) * math.radians(step_deg)
    return smoothness(np.arange(len(t)), np.column_stack([pos] * 3))["peak_jerk_deg_s3"]


MODEL_WINDOW_S = 0.02  # the drive model's own jerk: resolved at 20 ms (a 50 Hz moving mean)


def model_jerk(t: np.ndarray, v: np.ndarray, window_s: float = MODEL_WINDOW_S) -> dict:
    """Peak acceleration and jerk (deg/s^2, deg/s^3; the largest joint's) of a predicted curve's
    velocities `v` (N, 3) on its uniform grid `t`, each derivative after a moving mean over
    `window_s`: what the drive model says the joints do, at a resolution that no quantised
    200 Hz feed reaches (the drives' ramps switch acceleration within milliseconds)."""
    dt = float(np.median(np.diff(t)))
    n = max(1, int(round(window_s / dt)))
    kernel = np.ones(n) / n

    def mean(x: np.ndarray) -> np.ndarray:
        return np.column_stack([np.convolve(x[:, j], kernel, mode="same") for j in range(x.shape[1])])

    a = mean(np.gradient(mean(np.asarray(v, dtype=float)), dt, axis=0))
    j = np.gradient(a, dt, axis=0)
    return {
        "model_peak_jerk_deg_s3": round(float(np.degrees(np.max(np.abs(j)))), 1),
        "model_peak_accel_deg_s2": round(float(np.degrees(np.max(np.abs(a)))), 2),
    }


def as_feed(t: np.ndarray, q: np.ndarray, step_rad: float = 2 * math.pi / 4096, extra_s: float = 0.5) -> np.ndarray:
    """A predicted curve (times, joint states) as the encoder feed would show it: sampled at
    FEED_HZ, quantised to the joint encoders' step, held at its end for `extra_s`."""
    grid = np.arange(0.0, float(t[-1]) + extra_s, 1 / FEED_HZ)
    qs = np.column_stack([np.interp(grid, t, q[:, j]) for j in range(q.shape[1])])
    return np.round(qs / step_rad) * step_rad


def jerk_tradeoff(planner, motion, limits, gear_ratio: float, starts_deg, factors=(0.5, 1.0, 2.0, 4.0)) -> dict:
    """The jerk limit's price, predicted (no stack): for each start, the certified reset path,
    then each strategy's predicted curve (smooth at `factors` times the device's jerk limit)
    seen as the encoder feed and through this module's filter: motion time against the
    path's L-inf time at the speed limit, and peak jerk against synchronized's, both as the
    feed's filter reads it and as the drive model has it (model_jerk); and smooth at the
    device's jerk limit streamed through ramps at Table A3's acceleration (as it once was)."""
    import dataclasses

    from drivers.drive_model import ramp_limits
    from motion.prediction import plan_execution
    from planner.api import PlanRequest
    from planner.planners.base import linf_length

    tol = math.radians(0.5)
    v = limits.joint_speed(gear_ratio)
    rows = []
    for k, start in enumerate(starts_deg, start=1):
        q0 = np.radians(start)
        res = planner.plan(PlanRequest(q0, metric="time"))
        if not res.ok:
            rows.append({"start": k, "ok": False, "error": res.error.code})
            continue
        bound = linf_length(res.waypoints) / v
        choices = [("paper", None, None), ("synchronized", None, None)]
        choices += [("smooth", f, None) for f in factors] + [("smooth", 1.0, limits.ramp_accel_raw)]
        base = None
        for strategy, factor, accel_raw in choices:
            m = motion if factor is None else dataclasses.replace(motion, jerk_max=motion.jerk_max * factor)
            m = dataclasses.replace(m, stream_accel_raw=accel_raw)
            ex = plan_execution(q0, res.waypoints, strategy, limits, gear_ratio, tol, m)
            feed = as_feed(ex.t, ex.q)
            sm = smoothness(np.arange(len(feed)), feed) | model_jerk(ex.t, ex.v)
            if strategy == "synchronized":
                base = sm
            rows.append(
                {
                    "start": k,
                    "ok": True,
                    "strategy": strategy,
                    "jerk_max_deg_s3": None if factor is None else round(math.degrees(m.jerk_max), 1),
                    "stream_ramps": None if ex.stream_ramp_raw is None else ("table_a3" if accel_raw else "stream"),
                    "stream_accel_deg_s2": None
                    if ex.stream_ramp_raw is None
                    else round(math.degrees(ramp_limits(*ex.stream_ramp_raw, ex.stream_ramp_raw[1], gear_ratio)[1]), 1),
                    "motion_s": round(float(ex.t[-1]), 3),
                    "path_linf_s": round(bound, 3),
                    "ratio_to_bound": round(float(ex.t[-1]) / bound, 4),
                    **sm,
                    "peak_jerk_over_synchronized": _ratio(sm, base, "peak_jerk_deg_s3"),
                    "model_peak_jerk_over_synchronized": _ratio(sm, base, "model_peak_jerk_deg_s3"),
                }
            )
    return {
        "rows": rows,
        "filter": {"window_s": FILTER_WINDOW_S, "order": FILTER_ORDER, "floor_peak_jerk_deg_s3": filter_floor()},
        "model": {"window_s": MODEL_WINDOW_S, "what": "the predicted velocities, each derivative after a moving mean"},
    }


def _ratio(row: dict, base: dict | None, key: str) -> float | None:
    return None if base is None else round(row[key] / base[key], 3)
