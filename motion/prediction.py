"""The curve the drives will trace for a path and a strategy, known before the move starts.

The motor controller executes a path segment by segment: it writes each segment's ramp
registers and targets, and switches to the next segment when every joint is within the
tolerance of the current goal. Each drive then runs its own online trapezoid
(drivers.drive_model.ramp_step, the same model the simulated device moves by). So the joint
curve is determined by the start state, the segments and the drive model, and this module
predicts it by simulating exactly that: the controller's switching rule every control period,
each drive's trapezoid every `dt`.

- `paper`: every drive at the full Table A3 ramp limits; the curve leaves the straight
  segments (each joint arrives on its own schedule).
- `synchronized`: per segment, speed and acceleration registers scaled by each joint's
  share of the segment, so all joints arrive together and the curve follows the segment
  (up to the registers' integer quantisation, which the prediction includes). The drives
  come to rest at every via point before the next segment starts: each segment then starts
  from a known state, so the curve does not depend on when the switch was seen (a switch on
  the fly, with slowly decelerating joints, spreads the encoder's timing jitter over the
  rest of the move). A via point costs exactly its ramps.
- `smooth`: a jerk-limited reference through the waypoints (motion/smooth.py, Ruckig),
  streamed as targets every `stream_period`, passing each via point on the fly from `blend`
  before it. No switching rule: the stream runs on the controller's clock. Each drive's own
  ramp, at the Table A3 limits, moves from one target to the next (so the drive itself holds
  the speed and acceleration limits between targets), and the curve is its servo loop's
  response to that.

In every mode the drive's servo loop (drivers.drive_model.servo_step, the device file's
[servo]) moves the joint toward the reference, the trapezoid's state or the streamed target,
so the prediction includes its tracking error and its settling at the goal.

The predicted curve is then thinned to the points where it bends (Ramer-Douglas-Peucker at
`CHORD_TOL`): between kept points the curve stays within CHORD_TOL of the chord, so the
polyline is what the certifier checks. Why that is enough: a joint deviation d moves any
point of any solid by at most r_max * K * d (the certifier's own bound, planner/certify.py);
at CHORD_TOL = 0.005 deg and r_max * K below 600 mm that is under 0.06 mm, far inside the
margin / 2 = 1 mm of clearance the certifier keeps for the continuous motion.
"""

from __future__ import annotations

import math
from pathlib import Path

import numba
import numpy as np

import drivers.drive_model
from drivers.drive_model import ramp_limits, ramp_step, servo_step, target_reached
from drivers.sc040b import Limits
from motion.model import STRATEGIES, Execution, Motion, Segment
from planner.kernels.cache import drop_stale_cache

CHORD_TOL = math.radians(0.005)
CONTROL_PERIOD_S = 0.005  # how often the controller checks the switching rule
DT_S = 0.002  # drive model step
MAX_DURATION_S = 600.0


def segments_for(q_start: np.ndarray, waypoints: np.ndarray, strategy: str, limits: Limits) -> tuple[Segment, ...]:
    """The ramp registers and goals of every segment (the motor controller sends these)."""
    full = (limits.ramp_speed_raw,) * 3, (limits.ramp_accel_raw,) * 3
    out = []
    prev = np.asarray(q_start, dtype=float)
    for goal in np.asarray(waypoints, dtype=float)[1:]:
        if strategy == "synchronized":
            delta = np.abs(goal - prev)
            scale = delta / max(float(delta.max()), 1e-12)
            # Same-shape trapezoids scaled by each joint's share: all arrive together. Rounded
            # up (never past the limit, as scale <= 1), so no joint is slower than the slowest
            # joint's own trapezoid: the segment takes exactly that time.
            speed = tuple(max(1, math.ceil(limits.ramp_speed_raw * s - 1e-9)) for s in scale)
            accel = tuple(max(1, math.ceil(limits.ramp_accel_raw * s - 1e-9)) for s in scale)
            out.append(Segment(goal.copy(), speed, accel))
        else:
            out.append(Segment(goal.copy(), *full))
        prev = goal
    return tuple(out)


def _drive_limits(seg: Segment, gear_ratio: float) -> list[tuple[float, float, float]]:
    """Per joint (speed, accel, decel) of a segment's ramp registers (decel = accel)."""
    return [ramp_limits(s, a, a, gear_ratio) for s, a in zip(seg.speed_raw, seg.accel_raw)]


def predict(
    q_start: np.ndarray,
    segments: tuple[Segment, ...],
    tolerance: float,
    gear_ratio: float,
    rest_at_via_points: bool = False,
    dt: float = DT_S,
    control_period: float = CONTROL_PERIOD_S,
    *,
    servo: tuple[float, ...],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Simulate the controller's switching rule and the drives' trapezoids from rest at
    q_start: (times, joint states, joint velocities, the segment run after each sample), one
    sample per control period, the last at rest on the final goal. Compiled (numba, without
    the GIL): the motor service predicts on its control thread, and a long move is thousands
    of drive steps."""
    if not segments:  # (the compiled loop does not check its indices)
        raise ValueError("a curve needs at least one segment")
    goals = np.array([seg.goal for seg in segments], dtype=float).reshape(-1, 3)
    limits = np.array([_drive_limits(seg, gear_ratio) for seg in segments], dtype=float).reshape(-1, 3, 3)
    per_check = max(1, int(round(control_period / dt)))
    return _simulate(
        np.asarray(q_start, dtype=float),
        goals,
        limits,
        float(tolerance),
        bool(rest_at_via_points),
        float(dt),
        per_check,
        int(MAX_DURATION_S / dt),
        np.asarray(servo, dtype=float),
    )


def predict_stream(
    q_start: np.ndarray,
    targets: np.ndarray,
    period: float,
    servo: tuple[float, ...],
    ramp: tuple[float, float, float],
    dt: float = DT_S,
    control_period: float = CONTROL_PERIOD_S,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The drives' response to targets sent every `period` (position mode with ramp, the
    ramp at `ramp` = (speed, accel, decel) on every joint), from rest at q_start: (times,
    joint states, velocities, the target index after each sample), one sample per control
    period, the last with every drive at its final target."""
    per_target = max(1, math.ceil(period / dt - 1e-9))
    dt = period / per_target  # a whole number of steps per target
    per_check = max(1, int(round(control_period / dt)))
    return _simulate_stream(
        np.asarray(q_start, dtype=float),
        np.asarray(targets, dtype=float).reshape(-1, 3),
        float(dt),
        per_target,
        per_check,
        int(MAX_DURATION_S / dt),
        np.asarray(servo, dtype=float),
        np.asarray(ramp, dtype=float),
    )


def compile_prediction(motion: Motion) -> None:
    """Load predict()'s machine code now (compiling it once per install: qspm warm): the
    motor service calls this before it says ready, so its first move does not wait."""
    rest = np.zeros(3)
    predict(rest, (Segment(rest, (1, 1, 1), (1, 1, 1)),), 1e-3, 1.0, servo=motion.servo)
    predict_stream(rest, rest[None, :], 0.025, motion.servo, (1.0, 1.0, 1.0))


# numba's on-disk cache would keep the compiled drive model after an edit of ramp_step in
# drivers/drive_model.py; it is dropped whenever that file or this one changed (this module's
# is the only compiled code in motion/, whose cache that is).
drop_stale_cache(Path(__file__).parent, (Path(__file__), Path(drivers.drive_model.__file__)))
_ramp_step = numba.njit(nogil=True)(ramp_step)  # the drive model itself, compiled from its one source
_servo_step = numba.njit(nogil=True)(servo_step)


@numba.njit(nogil=True, cache=True)
def _servo_all(q, v, integ, ref, v_ref, servo, dt):
    """Every joint's servo loop one step toward its reference (no outside torque)."""
    for j in range(3):
        q[j], v[j], integ[j], _ = _servo_step(
            q[j],
            v[j],
            integ[j],
            ref[j],
            v_ref[j],
            servo[0],
            servo[1],
            servo[2],
            servo[3],
            servo[4],
            servo[5],
            servo[6],
            servo[7],
            0.0,
            dt,
        )


@numba.njit(nogil=True, cache=True)
def _reached(q, v, goal, servo):
    """Every drive reports its target reached (drive_model.target_reached: within a motor
    count, twice the hold band, its speed reading 0): what the controller waits for where the
    drives must rest."""
    for j in range(3):
        if not target_reached(q[j], v[j], goal[j], 2.0 * servo[7], servo[8]):
            return False
    return True


@numba.njit(nogil=True, cache=True)
def _record(n, cap, ts, qs, vs, ks, t, q, v, k):
    """One sample into the buffers, grown first when full: (count, capacity, buffers)."""
    if n == cap:
        cap, ts, qs, vs, ks = _grow(cap, n, ts, qs, vs, ks)
    ts[n] = t
    qs[n] = q
    vs[n] = v
    ks[n] = k
    return n + 1, cap, ts, qs, vs, ks


@numba.njit(nogil=True, cache=True)
def _grow(cap, n, ts, qs, vs, ks):
    cap *= 2
    ts2, qs2, vs2, ks2 = np.empty(cap), np.empty((cap, 3)), np.empty((cap, 3)), np.empty(cap, dtype=np.int64)
    ts2[:n], qs2[:n], vs2[:n], ks2[:n] = ts[:n], qs[:n], vs[:n], ks[:n]
    return cap, ts2, qs2, vs2, ks2


@numba.njit(nogil=True, cache=True)
def _simulate_stream(q_start, targets, dt, per_target, per_check, max_steps, servo, ramp):
    """predict_stream()'s loop: every dt each drive's ramp steps toward the target sent last
    and its servo loop moves the joint toward the ramp's state; every per_check steps a
    sample; done once every target is out and every drive reports it reached."""
    q = q_start.copy()
    v = np.zeros(3)
    integ = np.zeros(3)
    ref = q_start.copy()
    v_ref = np.zeros(3)
    cap = 1024
    ts, qs, vs, ks = np.empty(cap), np.empty((cap, 3)), np.empty((cap, 3)), np.empty(cap, dtype=np.int64)
    ts[0] = 0.0
    qs[0] = q
    vs[0] = v
    ks[0] = 0
    n = 1
    last = len(targets) - 1
    for step in range(1, max_steps + 1):
        i = min((step - 1) // per_target, last)
        for j in range(3):
            ref[j], v_ref[j] = _ramp_step(ref[j], v_ref[j], targets[i, j], ramp[0], ramp[1], ramp[2], dt)
        _servo_all(q, v, integ, ref, v_ref, servo, dt)
        if step % per_check:
            continue
        n, cap, ts, qs, vs, ks = _record(n, cap, ts, qs, vs, ks, step * dt, q, v, i)
        if i == last and _reached(q, v, targets[last], servo):
            break
    return ts[:n].copy(), qs[:n].copy(), vs[:n].copy(), ks[:n].copy()


@numba.njit(nogil=True, cache=True)
def _simulate(q_start, goals, limits, tolerance, rest_at_via_points, dt, per_check, max_steps, servo):
    """predict()'s loop: every dt each drive's trapezoid takes its step toward the current
    goal and its servo loop moves the joint toward the trapezoid's state; every per_check
    steps a sample, and the switch to the next segment once every joint is within tolerance
    (and, resting at via points, stopped)."""
    q = q_start.copy()
    v = np.zeros(3)
    integ = np.zeros(3)
    ref = q_start.copy()
    v_ref = np.zeros(3)
    cap = 1024
    ts = np.empty(cap)
    qs = np.empty((cap, 3))
    vs = np.empty((cap, 3))
    ks = np.empty(cap, dtype=np.int64)
    ts[0] = 0.0
    qs[0] = q
    vs[0] = v
    ks[0] = 0
    n = 1
    k = 0
    for step in range(1, max_steps + 1):
        for j in range(3):
            ref[j], v_ref[j] = _ramp_step(
                ref[j], v_ref[j], goals[k, j], limits[k, j, 0], limits[k, j, 1], limits[k, j, 2], dt
            )
        _servo_all(q, v, integ, ref, v_ref, servo, dt)
        if step % per_check:
            continue
        n, cap, ts, qs, vs, ks = _record(n, cap, ts, qs, vs, ks, step * dt, q, v, k)
        within = True
        for j in range(3):
            within = within and abs(q[j] - goals[k, j]) <= tolerance
        if within and not (rest_at_via_points and not _reached(q, v, goals[k], servo)):
            if k + 1 < len(goals):
                k += 1
                ks[n - 1] = k  # the targets of the next segment go out at this sample
            elif _reached(q, v, goals[k], servo):
                break
    return ts[:n].copy(), qs[:n].copy(), vs[:n].copy(), ks[:n].copy()


def thin(q: np.ndarray, tol: float = CHORD_TOL) -> np.ndarray:
    """Indices of the points to keep so that every dropped point lies within tol of the
    chord between its kept neighbours (Ramer-Douglas-Peucker, iterative)."""
    n = len(q)
    if n <= 2:
        return np.arange(n)
    keep = np.zeros(n, dtype=bool)
    keep[0] = keep[-1] = True
    stack = [(0, n - 1)]
    while stack:
        a, b = stack.pop()
        if b - a < 2:
            continue
        p = q[a + 1 : b]
        d = q[b] - q[a]
        L2 = float(d @ d)
        t = np.clip(((p - q[a]) @ d) / L2, 0.0, 1.0) if L2 > 0 else np.zeros(len(p))
        dist = np.linalg.norm(q[a] + t[:, None] * d - p, axis=1)
        i = int(np.argmax(dist))
        if dist[i] > tol:
            m = a + 1 + i
            keep[m] = True
            stack += [(a, m), (m, b)]
    return np.flatnonzero(keep)


def plan_execution(
    q_start: np.ndarray,
    waypoints: np.ndarray,
    strategy: str,
    limits: Limits,
    gear_ratio: float,
    tolerance: float,
    motion: Motion,
    blend: float | None = None,
) -> Execution:
    """The segments and the predicted, thinned curve of one move from rest at q_start
    (`smooth`: passing via points from `blend`, the motion model's unless given)."""
    if strategy not in STRATEGIES:
        raise ValueError(f"unknown execution strategy {strategy!r} (one of {', '.join(STRATEGIES)})")
    segments = segments_for(q_start, waypoints, strategy, limits)
    if strategy == "smooth":
        return _smooth_execution(q_start, waypoints, segments, limits, gear_ratio, motion, blend)
    t, q, v, seg = predict(
        q_start, segments, tolerance, gear_ratio, rest_at_via_points=strategy == "synchronized", servo=motion.servo
    )
    kept = thin(q)
    return Execution(strategy, segments, t, q, q[kept], v, seg, kept)


STREAM_ACCEL_MARGIN = 1.1  # the stream's ramp acceleration over the reference's peak


def stream_accel_raw(limits: Limits, gear_ratio: float, jerk_max: float) -> int:
    """The ramp acceleration register (= deceleration) while a `smooth` stream runs: the
    smallest raw value at or above the jerk-limited reference's peak acceleration (a
    rest-to-rest motion at the speed limit peaks at sqrt(v_max * j_max)), never above Table A3.
    Why not Table A3's: between two targets each drive's trapezoid switches between speeding
    up and braking, and the joint's jerk is set by that switch (the servo loop's response to
    an acceleration step), so it scales with this register, not with the reference's jerk."""
    need = min(limits.joint_accel(gear_ratio), math.sqrt(limits.joint_speed(gear_ratio) * jerk_max))
    per_raw = limits.joint_accel(gear_ratio) / limits.ramp_accel_raw
    return int(min(limits.ramp_accel_raw, max(1, math.ceil(STREAM_ACCEL_MARGIN * need / per_raw - 1e-9))))


def _smooth_execution(q_start, waypoints, segments, limits: Limits, gear_ratio: float, motion: Motion, blend):
    """`smooth`: the jerk-limited reference at the stream rate, and the servo loops' response
    through the drives' ramps at the stream's acceleration."""
    from motion.smooth import reference

    accel_raw = motion.stream_accel_raw or stream_accel_raw(limits, gear_ratio, motion.jerk_max)
    ramp = ramp_limits(limits.ramp_speed_raw, accel_raw, accel_raw, gear_ratio)
    targets, heading = reference(
        q_start,
        waypoints,
        limits.joint_speed(gear_ratio),
        min(limits.joint_accel(gear_ratio), ramp[1]),
        motion.jerk_max,
        motion.stream_period,
        motion.blend if blend is None else blend,
    )
    t, q, v, index = predict_stream(q_start, targets, motion.stream_period, motion.servo, ramp)
    segment = heading[index] - 1
    kept = thin(q)
    return Execution(
        "smooth",
        segments,
        t,
        q,
        q[kept],
        v,
        segment,
        kept,
        targets,
        motion.stream_period,
        heading - 1,
        (limits.ramp_speed_raw, accel_raw),
    )
