"""The `smooth` strategy's reference: a path's waypoints as a jerk-limited joint curve,
sampled at the stream rate, each target carried out by the drive's own ramp (at the
stream's acceleration: motion.prediction.stream_accel_raw).

Ruckig (PyPI `ruckig`) computes it: time-optimal under per-joint speed, acceleration and jerk
limits, from any state, in one call per sample, so it runs here exactly as an online
trajectory generator would on the drive. Why Ruckig and not TOPP-RA: between via points the
path is straight, and Ruckig's phase synchronisation keeps a rest-to-rest motion on the
straight segment exactly (every joint's profile a scaled copy of the others'), with the jerk
bounded; TOPP-RA would time-parameterise a given geometric path but bounds acceleration, not
jerk. Near a via point the next target is taken on the fly when the reference is within
`blend` (L-inf) of it, so the motion passes without stopping; the curve then leaves the
segments by a little near the corner, which the motor service certifies like every curve
(its predicted response in the execution tube). With blend 0 the reference rests at every
via point and never leaves the segments.
"""

from __future__ import annotations

import numpy as np
from ruckig import InputParameter, OutputParameter, Result, Ruckig, Synchronization

MAX_SAMPLES = 200_000  # a reference this long (about an hour at 40 Hz) is refused, not streamed


def reference(
    q_start: np.ndarray,
    waypoints: np.ndarray,
    v_max: float,
    a_max: float,
    j_max: float,
    period: float,
    blend: float,
) -> tuple[np.ndarray, np.ndarray]:
    """(targets (K, 3) rad, one per stream period from the first at q_start, the last on the
    final waypoint at rest; the waypoint each sample heads for (K,))."""
    wp = np.asarray(waypoints, dtype=float)
    otg, inp, out = Ruckig(3, period), InputParameter(3), OutputParameter(3)
    inp.current_position = list(map(float, q_start))
    inp.current_velocity = inp.current_acceleration = [0.0, 0.0, 0.0]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [v_max] * 3, [a_max] * 3, [j_max] * 3
    inp.synchronization = Synchronization.Phase
    k = 1
    inp.target_position = list(map(float, wp[k]))
    targets, heading = [np.asarray(q_start, dtype=float).copy()], [k]
    while len(targets) < MAX_SAMPLES:
        result = otg.update(inp, out)
        if result not in (Result.Working, Result.Finished):
            raise ValueError(f"no jerk-limited curve through these waypoints (Ruckig: {result})")
        targets.append(np.array(out.new_position))
        heading.append(k)
        out.pass_to_input(inp)
        last = k + 1 == len(wp)
        near = float(np.max(np.abs(np.array(out.new_position) - wp[k]))) <= blend
        if result == Result.Finished or (near and not last and blend > 0):
            if last:
                return np.array(targets), np.array(heading)
            k += 1
            inp.target_position = list(map(float, wp[k]))
    raise ValueError(f"a jerk-limited curve of more than {MAX_SAMPLES} stream periods is not streamed")
