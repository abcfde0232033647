"""The drive model: how an SC040B moves in position-with-ramp mode. The one source of it:
the simulated device moves by it and the motor service predicts its curves by it (they import
this module and nothing else of the driver)."""

from __future__ import annotations

import math

from drivers.sc040b import ACCEL_SCALE, SPEED_SCALE


def ramp_limits(speed_raw: int, accel_raw: int, decel_raw: int, gear_ratio: float) -> tuple[float, float, float]:
    """Joint-side (speed rad/s, accel rad/s^2, decel rad/s^2) of raw ramp register values."""
    v = math.radians(speed_raw * SPEED_SCALE) / gear_ratio
    return v, math.radians(accel_raw * ACCEL_SCALE) / gear_ratio, math.radians(decel_raw * ACCEL_SCALE) / gear_ratio


def ramp_step(
    q: float, v: float, goal: float, v_max: float, a_max: float, dec: float, dt: float
) -> tuple[float, float]:
    """One time step of the drive's online trapezoid (position-with-ramp mode): never faster
    than what still stops at the goal, speed and acceleration limited. The one model of the
    drive: the simulated device moves by it, the motor service predicts its curves by it."""
    dist = goal - q
    v_des = math.copysign(min(v_max, math.sqrt(2 * dec * abs(dist))), dist)
    speeding_up = abs(v_des) > abs(v) and v_des * v >= 0
    limit = (a_max if speeding_up else dec) * dt
    v += max(-limit, min(limit, v_des - v))
    nxt = q + v * dt
    if abs(dist) < 1e-9 or (goal - nxt) * dist <= 0:  # arrived, or would cross
        return goal, 0.0
    return nxt, v


QUICK_STOP_DECEL_FACTOR = 2.0  # a quick stop brakes at this many times the ramp's deceleration


def quick_stop_decel(dec: float) -> float:
    """The deceleration (rad/s^2) a drive brakes at on a quick stop, from its ramp's."""
    return QUICK_STOP_DECEL_FACTOR * dec


def trapezoid_time(distance: float, v_max: float, a_max: float) -> float:
    """Time of a rest-to-rest move with a trapezoidal (or triangular) speed profile."""
    d = abs(distance)
    if d == 0:
        return 0.0
    if d >= v_max * v_max / a_max:
        return d / v_max + v_max / a_max
    return 2 * math.sqrt(d / a_max)
