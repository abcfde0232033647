"""The execution tube: how far from its predicted curve the device may be while it runs a
move, what that radius is made of, and the monitor that holds the device to it.

A move's curve is certified with every state within the radius (planner/tube.py, and the
certifier's tube rule in planner/certify.py). The radius of a segment is the sum of:
- `limit`: the monitor's threshold. The motor service compares each measured state with
  the predicted curve at the same instant (within `window` either side: the three drives'
  targets leave one after the other on the bus) and stops the move beyond it (TUBE_EXCEEDED);
- `encoder_step`: the reading against the true state, one count on every joint (L2);
- `chord`: the certified polyline against the predicted curve (trajectory.CHORD_TOL);
- growth while a stop is decided: the distance to a curve grows at most at the device's own
  speed, which the drives hold to their ramp speed registers, for `detection_s` (one encoder
  period, then the stop thread's check of the reading and its quick stop, STOP_PATH_S);
- braking: a quick stop brakes each joint on its own at quick_stop_decel of its ramp
  deceleration, from at most its ramp speed: v^2 / (2 b) on each joint (L2);
- the prediction's own error at an on-the-fly switch (`paper`): the controller switches to
  the next targets when it reads the device within tolerance, up to `switch_late_s` after
  the prediction does (the reading's age, its quantisation, the control cycle, the three
  targets' writes), so the device starts the next segment from where it got meanwhile, up
  to the speed at the switch times that lateness from the predicted curve. The monitor's
  limit for such a segment grows by the same amount. `synchronized` rests at its via
  points: its segments start where predicted. `smooth` streams each set of three targets
  as three exchanges one after the other, up to 28 ms apart on a loaded host, so one joint
  follows its targets after the others. The monitor reads each joint as if its targets had
  gone out with the set's mean (the motor service reports when each went out; their offsets
  averaged over the last three sets), so what is left is how much one set's offsets differ
  from that average, `stream_skew_s`: on each segment the speed there times that, in the
  radius and in the monitor's limit alike.
The last two make the stop certified too: whatever instant a quick stop starts at (e-stop,
watchdog, tube exceeded), the braking curve stays within the certified tube.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drivers.drive_model import quick_stop_decel, ramp_limits
from motion.model import Execution
from motion.prediction import CHORD_TOL
from planner.polyline import nearest_segment
from planner.tube import Tube

# From a reading to every drive told to stop: the motor service's stop thread checks each
# reading as it arrives and writes the quick stop through the bus's urgent gate, the path of
# an e-stop, whose put -> quick stop on every drive `qspm bench latency` holds below this.
STOP_PATH_S = 0.010
# How late an on-the-fly switch may come after the predicted one, as the distance it leaves
# divided by the speed at the switch: the reading's age and quantisation, the control cycle and
# the three targets' writes; twice what simulated `paper` moves show, for a loaded host
# (docs/planning.md, "The execution tube"; the figures in the CHANGELOG).
SWITCH_LATE_S = 0.050
# What is left of a `smooth` set's skew once the monitor reads each joint at its targets'
# averaged offset from the set's mean (motion.monitor.MoveMonitor.deviation): how much one
# set's offsets differ from that average, which the motor service's `move_ended` lines report
# (stream_offset_residual_ms_max); a few times what they show, for a loaded host.
STREAM_SKEW_S = 0.010
# A start without room for the device to stray by what the monitor allows (the device was
# left at ∂A3) may have no tube growing from it. A reset must still work from there, so the
# motor service then tries the tube beginning at each of these distances from the start (the
# curve alone certified before it), and last the curve alone. The first is more than the
# taper's own reach (0.688 deg / TAPER_SLOPE = 2.75 deg).
START_ZONES = tuple(math.radians(d) for d in (3.0, 10.0, 30.0))
TAPER_SLOPE = 0.25  # planner/tube.py: how fast the radius may grow away from the ends


@dataclass(frozen=True)
class RadiusBudget:
    """The parts of the execution tube's radius (rad, s) that do not depend on the move."""

    limit: float
    window: float
    encoder_step: float
    chord: float
    detection_s: float
    switch_late_s: float = SWITCH_LATE_S
    stream_skew_s: float = STREAM_SKEW_S

    @classmethod
    def of(cls, limit: float, window: float, counts_per_rev: int, encoder_hz: float) -> RadiusBudget:
        step = 2 * math.pi / counts_per_rev
        return cls(
            limit=limit,
            window=window,
            encoder_step=math.sqrt(3.0) * step,
            chord=CHORD_TOL,
            detection_s=1.0 / encoder_hz + STOP_PATH_S,
        )

    def segment_radius(self, speed_raw, accel_raw, gear_ratio: float) -> float:
        """The radius along one segment, from its ramp registers (speed and deceleration)."""
        v, dec = np.empty(3), np.empty(3)
        for j in range(3):
            v[j], _, dec[j] = ramp_limits(speed_raw[j], accel_raw[j], accel_raw[j], gear_ratio)
        return self._radius(v, dec)

    def stream_radii(self, ex: Execution, gear_ratio: float) -> np.ndarray:
        """The radius along each segment of a stream (rad): each joint's top predicted speed on
        it, braked by a quick stop from the stream's ramp (Execution.stream_ramp_raw), which is
        gentler than Table A3's."""
        speed_raw, accel_raw = ex.stream_ramp_raw
        _, _, dec = ramp_limits(speed_raw, accel_raw, accel_raw, gear_ratio)
        out = np.empty(len(ex.segments))
        for k in range(len(ex.segments)):
            on = ex.segment == k
            v = np.abs(ex.v[on]).max(axis=0) if on.any() else np.zeros(3)
            out[k] = self._radius(v, np.full(3, dec))
        return out

    def _radius(self, v: np.ndarray, dec: np.ndarray) -> float:
        """The limit, the reading's step, the chord, the growth over the detection time at
        speeds v, and the quick stop's distance from v at each joint's deceleration dec."""
        brake = v * v / (2 * quick_stop_decel(dec))
        growth = float(np.linalg.norm(v)) * self.detection_s
        return self.limit + self.encoder_step + self.chord + growth + float(np.linalg.norm(brake))

    def switch_errors(self, ex: Execution) -> np.ndarray:
        """Per segment (rad): how far the execution may leave the device from the predicted
        curve by when its targets go out: for `paper`, a late on-the-fly switch into it (the
        speed at the predicted switch times switch_late_s; 0 for the first segment); for a
        stream, the skew between a set's three targets (the segment's top speed times
        stream_skew_s); 0 for a curve that rests at its via points."""
        out = np.zeros(len(ex.segments))
        if ex.streamed:  # the targets' own speed (the stream's steps), not the servo's transients
            speed = np.zeros(len(ex.stream))
            speed[1:] = np.linalg.norm(np.diff(ex.stream, axis=0), axis=1) / ex.stream_period
            for k in range(len(ex.segments)):
                on = ex.stream_segment == k
                out[k] = float(speed[on].max()) * self.stream_skew_s if on.any() else 0.0
            return out
        if not ex.switches_on_the_fly:
            return out
        for k in range(1, len(ex.segments)):
            at = int(np.searchsorted(ex.segment, k))  # the sample where segment k's targets go out
            out[k] = float(np.linalg.norm(ex.v[min(at, len(ex.v) - 1)])) * self.switch_late_s
        return out

    def limits_for(self, ex: Execution) -> np.ndarray:
        """The monitor's limit on each segment of the move (rad): the device file's, and a late
        switch's error on the segments entered on the fly."""
        return self.limit + self.switch_errors(ex)

    def tube_for(self, ex: Execution, gear_ratio: float, start_exempt: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """The curve with its taper waypoints, and the radius at every waypoint (rad); with
        `start_exempt`, none within that distance of the start (Tube.start_exempt)."""
        if ex.streamed:
            seg_radius = self.stream_radii(ex, gear_ratio)
        else:
            seg_radius = np.array([self.segment_radius(s.speed_raw, s.accel_raw, gear_ratio) for s in ex.segments])
        seg_radius = seg_radius + self.switch_errors(ex)
        # each kept sample: the larger radius of the segments run just before and after it
        seg = ex.segment[ex.kept]
        before = ex.segment[np.maximum(ex.kept - 1, 0)]
        radius = np.maximum(seg_radius[seg], seg_radius[before])
        return self.make_tube(float(radius.max()), start_exempt).along(ex.curve, radius)

    def make_tube(self, radius: float, start_exempt: float = 0.0) -> Tube:
        """The tube of that radius with this budget's ends. At the goal the drives settle on
        their targets (the controller waits for every drive to report it reached), so what is
        left there is the reading's step and the chord, not the switching tolerance. A goal must
        have room for what the monitor lets the device stray by as it comes to rest there: the
        limit, the step and the chord (the parts that do not shrink with the speed)."""
        return Tube(
            radius, min(self.encoder_step + self.chord, radius), TAPER_SLOPE, min(self.room, radius), start_exempt
        )

    @property
    def room(self) -> float:
        """What the device may stray by from its curve however slowly it moves: the monitor's
        limit, an encoder step and the chord. A goal must leave this much room in A3 (the
        planner refuses one that does not), and a start that does not is at ∂A3."""
        return self.limit + self.encoder_step + self.chord

    def planning_tube(self, limits, gear_ratio: float) -> Tube:
        """The tube the planner certifies its answers in: the widest a segment can need (every
        drive at the Table A3 ramp limits), so a path certified in it leaves room for the
        `synchronized` curve; a `paper` curve needs more after its on-the-fly switches, and
        where it has no room the motor service runs the path synchronized."""
        full = (limits.ramp_speed_raw,) * 3, (limits.ramp_accel_raw,) * 3
        return self.make_tube(self.segment_radius(*full, gear_ratio))

    def describe(self) -> dict:
        """The parts in degrees (the state message's and the docs' figures)."""
        return {
            "limit_deg": round(math.degrees(self.limit), 4),
            "window_s": self.window,
            "encoder_step_deg": round(math.degrees(self.encoder_step), 4),
            "chord_deg": round(math.degrees(self.chord), 4),
            "detection_s": round(self.detection_s, 4),
            "switch_late_s": self.switch_late_s,
            "stream_skew_s": self.stream_skew_s,
        }


def deviation(ex: Execution, t_pred: float, q: np.ndarray, window: float) -> float:
    """Distance (rad, L2) from the measured state q to the predicted curve between the
    instants t_pred - window and t_pred + window (the polyline through its samples)."""
    t = ex.t
    i0 = max(0, int(np.searchsorted(t, t_pred - window, side="left")) - 1)
    i1 = min(len(t), int(np.searchsorted(t, t_pred + window, side="right")) + 1)
    return nearest_segment(q, ex.q[i0:i1])[1]


def radius_budget(device) -> RadiusBudget:
    """The execution tube's parts for a device (drivers.config.DeviceConfig): its monitor
    limit and window, its encoder's resolution and rate."""
    from drivers.encoder_protocol import COUNTS_PER_REV

    x = device.execution
    return RadiusBudget.of(math.radians(x.tube_limit_deg), x.tube_window_s, COUNTS_PER_REV, device.encoders.rate_hz)


def planning_tube(device) -> Tube:
    """The tube a planner serving this device certifies its answers in (RadiusBudget.planning_tube)."""
    from drivers.sc040b import table_a3_limits

    return radius_budget(device).planning_tube(table_a3_limits(device.motors), device.motors.gear_ratio)
