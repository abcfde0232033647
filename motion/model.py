"""The motion model's data: what a device's drives do besides their ramp registers (`Motion`),
the segments a move sends, and a move as the drives will run it (`Execution`: the segments or
the stream, and the predicted curve that is certified)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

STRATEGIES = ("paper", "synchronized", "smooth")


@dataclass(frozen=True)
class Motion:
    """What a curve's prediction needs of the device besides the ramp registers: the servo
    loop (drivers.config.ServoConfig.params) and the `smooth` strategy's limits and stream."""

    servo: tuple[float, ...]  # drivers.config.ServoConfig.params: servo_step's gains and the reached speed
    jerk_max: float  # rad/s^3 at the joint
    stream_period: float  # s between streamed targets
    blend: float  # rad (L-inf): a via point is passed on the fly from this far
    stream_accel_raw: int | None = None  # the stream's ramp acceleration register; None: stream_accel_raw()

    @classmethod
    def of(cls, device) -> Motion:
        """The motion model of a device (drivers.config.DeviceConfig)."""
        x = device.execution
        return cls(
            device.servo.params(device.motors),
            device.motors.joint_jerk_max,
            1.0 / x.stream_hz,
            math.radians(x.blend_deg),
        )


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
    stream: np.ndarray | None = None  # (K, 3) rad, `smooth`: the targets sent every stream_period
    stream_period: float = 0.0
    stream_segment: np.ndarray | None = None  # (K,) int, the segment each streamed target belongs to
    # `smooth`: every drive's ramp registers (speed, accel = decel) while it streams
    stream_ramp_raw: tuple[int, int] | None = None

    def segment_start(self, k: int) -> float:
        """When (s, on the prediction's clock) segment k's targets are sent: the sample at
        which the controller switched to it (0 for the first)."""
        first = np.flatnonzero(self.segment == k)
        return float(self.t[first[0]]) if len(first) and k > 0 else 0.0

    @property
    def rest_at_via_points(self) -> bool:
        return self.strategy == "synchronized"

    @property
    def switches_on_the_fly(self) -> bool:
        """Whether the controller switches targets when it reads the device near a via point
        (`paper`): later than predicted by up to the reading's age and the bus."""
        return self.strategy == "paper"

    @property
    def streamed(self) -> bool:
        return self.stream is not None
