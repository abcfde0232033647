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

The predicted curve is then thinned to the points where it bends (Ramer-Douglas-Peucker at
`CHORD_TOL`): between kept points the curve stays within CHORD_TOL of the chord, so the
polyline is what the certifier checks. Why that is enough: a joint deviation d moves any
point of any solid by at most r_max * K * d (the certifier's own bound, planner/certify.py);
at CHORD_TOL = 0.005 deg and r_max * K below 600 mm that is under 0.06 mm, far inside the
margin / 2 = 1 mm of clearance the certifier keeps for the continuous motion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np

import drivers.drive_model
from drivers.drive_model import ramp_limits, ramp_step
from drivers.sc040b import Limits
from planner.kernels.cache import drop_stale_cache

CHORD_TOL = math.radians(0.005)
CONTROL_PERIOD_S = 0.005  # how often the controller checks the switching rule
DT_S = 0.002  # drive model step
MAX_DURATION_S = 600.0


@dataclass(frozen=True)
class Segment:
    goal: np.ndarray  # (3,) rad
    speed_raw: tuple[int, int, int]  # ramp speed register per joint
    accel_raw: tuple[int, int, int]  # ramp accel (= decel) register per joint


@dataclass(frozen=True)
class Execution:
    """A path as the drives will run it: the segments to send and the predicted curve."""

    strategy: str
    segments: tuple[Segment, ...]
    t: np.ndarray  # (N,) s, predicted sample times from the first command
    q: np.ndarray  # (N, 3) rad, predicted joint curve (every control period)
    curve: np.ndarray  # (M, 3) rad, the thinned polyline that is certified
    v: np.ndarray  # (N, 3) rad/s, predicted joint velocities
    segment: np.ndarray  # (N,) int, the segment the controller runs at each sample
    kept: np.ndarray  # (M,) int, the samples the curve kept (curve = q[kept])

    def segment_start(self, k: int) -> float:
        """When (s, on the prediction's clock) segment k's targets are sent: the sample at
        which the controller switched to it (0 for the first)."""
        first = np.flatnonzero(self.segment == k)
        return float(self.t[first[0]]) if len(first) and k > 0 else 0.0

    @property
    def rest_at_via_points(self) -> bool:
        return self.strategy == "synchronized"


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
    )


def compile_prediction() -> None:
    """Load predict()'s machine code now (compiling it once per install: qspm warm): the
    motor service calls this before it says ready, so its first move does not wait."""
    rest = np.zeros(3)
    predict(rest, (Segment(rest, (1, 1, 1), (1, 1, 1)),), 1e-3, 1.0)


# numba's on-disk cache would keep the compiled drive model after an edit of ramp_step in
# drivers/drive_model.py; it is dropped whenever that file or this one changed (this module's
# is the only compiled code in services/, whose cache that is).
drop_stale_cache(Path(__file__).parent, (Path(__file__), Path(drivers.drive_model.__file__)))
_ramp_step = numba.njit(nogil=True)(ramp_step)  # the drive model itself, compiled from its one source


@numba.njit(nogil=True, cache=True)
def _simulate(q_start, goals, limits, tolerance, rest_at_via_points, dt, per_check, max_steps):
    """predict()'s loop: every dt each joint takes its drive's trapezoid step toward the
    current goal; every per_check steps a sample, and the switch to the next segment once
    every joint is within tolerance (and, resting at via points, stopped)."""
    q = q_start.copy()
    v = np.zeros(3)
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
            q[j], v[j] = _ramp_step(q[j], v[j], goals[k, j], limits[k, j, 0], limits[k, j, 1], limits[k, j, 2], dt)
        if step % per_check:
            continue
        if n == cap:  # grow the sample buffers
            cap *= 2
            ts2, qs2, vs2, ks2 = np.empty(cap), np.empty((cap, 3)), np.empty((cap, 3)), np.empty(cap, dtype=np.int64)
            ts2[:n], qs2[:n], vs2[:n], ks2[:n] = ts[:n], qs[:n], vs[:n], ks[:n]
            ts, qs, vs, ks = ts2, qs2, vs2, ks2
        ts[n] = step * dt
        qs[n] = q
        vs[n] = v
        ks[n] = k
        n += 1
        within = True
        moving = False
        for j in range(3):
            within = within and abs(q[j] - goals[k, j]) <= tolerance
            moving = moving or v[j] != 0.0
        if within and not (rest_at_via_points and moving):
            if k + 1 < len(goals):
                k += 1
                ks[n - 1] = k  # the targets of the next segment go out at this sample
            elif not moving:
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
    q_start: np.ndarray, waypoints: np.ndarray, strategy: str, limits: Limits, gear_ratio: float, tolerance: float
) -> Execution:
    """The segments and the predicted, thinned curve of one move from rest at q_start."""
    segments = segments_for(q_start, waypoints, strategy, limits)
    t, q, v, seg = predict(q_start, segments, tolerance, gear_ratio, rest_at_via_points=strategy == "synchronized")
    kept = thin(q)
    return Execution(strategy, segments, t, q, q[kept], v, seg, kept)
