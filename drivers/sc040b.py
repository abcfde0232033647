"""The Simplex Motion SC040B drive as data: its register map, modes, status bits, raw units
and the Table A3 limits in raw register values. No I/O: the Modbus link (modbus_link.py)
carries the words, the motor interface (motors.py) decides what may be written.

Register numbers are the vendor manual's (1-based); pymodbus addresses are one less.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from drivers.config import MotorConfig


@dataclass(frozen=True)
class Register:
    number: int  # 1-based, as in the manual
    words: int  # 1 or 2 (int32, high word first)
    signed: bool
    note: str

    @property
    def address(self) -> int:
        return self.number - 1


# The one register table (docs/deployment.md prints it).
REGISTERS: dict[str, Register] = {
    "position": Register(200, 2, True, "motor position, counts (int32, high word first)"),
    "speed": Register(202, 1, True, "raw * 16 * 360 / 4096 = deg/s, motor side"),
    "torque": Register(203, 1, True, "mNm"),
    "torque_max": Register(204, 1, False, "mNm"),
    "options": Register(212, 1, False, "bits 12-15 select 4096 / 8192 / 16384 counts per rev"),
    "ramp_speed_max": Register(351, 1, False, "same scale as speed"),
    "ramp_accel_max": Register(353, 1, False, "raw * 256 * 360 / 4096 = deg/s^2, motor side"),
    "ramp_decel_max": Register(354, 1, False, "same scale as ramp_accel_max"),
    "mode": Register(400, 1, False, "0 off, 1 reset, 5 quick stop, 20 position, 21 position with ramp, 40 torque"),
    "status": Register(410, 1, False, "drive status bits"),
    "error": Register(415, 1, False, "drive error code"),
    "target": Register(450, 2, True, "int32 target; torque: +-32767 = +-full torque"),
    "target_select": Register(452, 1, False, "0 = target from the register"),
}

MODE_OFF, MODE_RESET, MODE_QUICK_STOP, MODE_POSITION, MODE_POSITION_RAMP, MODE_TORQUE = 0, 1, 5, 20, 21, 40
MODES = {MODE_OFF, MODE_RESET, MODE_QUICK_STOP, MODE_POSITION, MODE_POSITION_RAMP, MODE_TORQUE}
MOTION_MODES = {MODE_POSITION, MODE_POSITION_RAMP, MODE_TORQUE}
STATUS_TARGET_REACHED = 1 << 0
STATUS_MOVING = 1 << 1
SPEED_SCALE = 16 * 360 / 4096  # deg/s per raw unit
ACCEL_SCALE = 256 * 360 / 4096  # deg/s^2 per raw unit


def to_words(value: int, reg: Register) -> list[int]:
    """A value as the register's 16-bit words (two's complement, high word first)."""
    bits = 16 * reg.words
    lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if reg.signed else (0, (1 << bits) - 1)
    if not lo <= value <= hi:
        raise ValueError(f"{value} does not fit register {reg.number}")
    v = value & ((1 << bits) - 1)
    return [(v >> 16) & 0xFFFF, v & 0xFFFF] if reg.words == 2 else [v]


def from_words(words: list[int], reg: Register) -> int:
    v = (words[0] << 16) | words[1] if reg.words == 2 else words[0]
    bits = 16 * reg.words
    if reg.signed and v >= 1 << (bits - 1):
        v -= 1 << bits
    return v


@dataclass(frozen=True)
class Limits:
    """Raw register values for the Table A3 limits, and what they mean at the joint."""

    ramp_speed_raw: int
    ramp_accel_raw: int
    torque_max_mNm: int

    def joint_speed(self, gear_ratio: float) -> float:
        return math.radians(self.ramp_speed_raw * SPEED_SCALE) / gear_ratio

    def joint_accel(self, gear_ratio: float) -> float:
        return math.radians(self.ramp_accel_raw * ACCEL_SCALE) / gear_ratio


def table_a3_limits(cfg: MotorConfig) -> Limits:
    """Table A3 driver limits as raw values, rounded down so they are never exceeded."""
    speed = int(math.floor(cfg.speed_max_rpm * 6.0 / SPEED_SCALE))  # rpm -> deg/s is * 6
    accel = int(math.floor(cfg.accel_max_rpm_s * 6.0 / ACCEL_SCALE))
    return Limits(speed, accel, int(cfg.torque_max_mNm))
