"""Device configuration (TOML): serial links, encoder calibration, motor bus and limits.

Validated at load, naming the bad field, like the geometry file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from drivers.encoder_protocol import EncoderCalibration
from schemas.fields import FieldError, Fields, parse_toml


class ConfigError(FieldError):
    kind = "device config"


@dataclass(frozen=True)
class EncoderConfig:
    baudrate: int
    rate_hz: float
    calibration: EncoderCalibration
    stale_after_s: float


@dataclass(frozen=True)
class MotorConfig:
    baudrate: int
    parity: str
    bytesize: int
    stopbits: int
    timeout_s: float
    retries: int
    slave_ids: tuple[int, int, int]
    gear_ratio: float
    counts_per_rev: int
    torque_max_mNm: float
    quick_stop_torque_mNm: float
    speed_max_rpm: float
    accel_max_rpm_s: float
    full_torque_mNm: float
    broadcast_quick_stop: bool = False  # one broadcast frame (id 0) stops every drive at once
    jerk_max_rpm_s2: float = 160.0  # the `smooth` strategy's jerk limit (motor side)

    @property
    def joint_speed_max(self) -> float:
        """rad/s at the joint (10 rpm / g_r = 6.90 deg/s)."""
        return self.speed_max_rpm * 2 * math.pi / 60 / self.gear_ratio

    @property
    def joint_accel_max(self) -> float:
        """rad/s^2 at the joint (190 rpm/s / g_r = 131.1 deg/s^2)."""
        return self.accel_max_rpm_s * 2 * math.pi / 60 / self.gear_ratio

    @property
    def joint_jerk_max(self) -> float:
        """rad/s^3 at the joint (160 rpm/s^2 / g_r = 110.4 deg/s^3)."""
        return self.jerk_max_rpm_s2 * 2 * math.pi / 60 / self.gear_ratio

    @property
    def joint_torque_max(self) -> float:
        """N m at the joint that the drives' torque limit allows (Table A3: 0.87 N m)."""
        return self.torque_max_mNm / 1000.0 * self.gear_ratio


@dataclass(frozen=True)
class ServoConfig:
    """The drive's servo loop and the joint it moves (drivers/drive_model.servo_step): what
    the twin moves by and the motor service predicts by. Joint side, SI."""

    bandwidth_hz: float = 20.0
    damping: float = 1.0
    integral_hz: float = 2.0
    joint_inertia_kgm2: float = 0.004
    viscous_Nms: float = 0.02
    coulomb_Nm: float = 0.01

    def params(self, motors: MotorConfig) -> tuple[float, ...]:
        """servo_step's (kp, kd, ki, tau_max, inertia, viscous, coulomb, hold_band) for these motors,
        and the speed under which the drive's speed register reads 0 (drive_model.target_reached):
        the hold band is half a motor encoder count at the joint."""
        from drivers.drive_model import servo_gains

        kp, kd, ki = servo_gains(self.bandwidth_hz, self.damping, self.integral_hz, self.joint_inertia_kgm2)
        from drivers.sc040b import SPEED_SCALE

        hold = 0.5 * 2 * math.pi / (motors.counts_per_rev * motors.gear_ratio)
        still = 0.5 * math.radians(SPEED_SCALE) / motors.gear_ratio
        return (
            kp,
            kd,
            ki,
            motors.joint_torque_max,
            self.joint_inertia_kgm2,
            self.viscous_Nms,
            self.coulomb_Nm,
            hold,
            still,
        )


@dataclass(frozen=True)
class ExecutionConfig:
    """How closely a move must follow its predicted curve (motion/budget.py)."""

    tube_limit_deg: float = 0.2  # the monitor stops a move whose measured state is farther
    tube_window_s: float = 0.05  # ... from the predicted curve within this either side of its instant
    stream_hz: float = 20.0  # `smooth`: sets of three position targets a second (the bus carries ~39)
    blend_deg: float = 3.0  # `smooth`: a via point is passed on the fly from this far (L-inf)
    hand_back: bool = True  # a move the device leaves its tube in is handed back to the hand (INTERFERENCE)
    torque_limit_hold_s: float = 0.1  # ... as is one in which a drive sits at its torque limit this long


@dataclass(frozen=True)
class DeviceConfig:
    name: str
    source: str
    encoders: EncoderConfig
    motors: MotorConfig
    execution: ExecutionConfig = ExecutionConfig()
    servo: ServoConfig = ServoConfig()


def default_device_path() -> Path:
    return Path(str(resources.files("drivers") / "data" / "device_sim.toml"))


def parse_device(text: str, source: str = "<string>") -> DeviceConfig:
    doc = Fields(parse_toml(text, ConfigError), "", ConfigError)
    if doc.sub("meta", {}).get("schema_version", None) != 1:
        raise ConfigError("meta.schema_version", "expected 1")
    e, m = doc.sub("encoders"), doc.sub("motors")
    enc = _encoders(e)
    ids = m.get("slave_ids")
    if (
        not isinstance(ids, list)
        or len(ids) != 3
        or len(set(ids)) != 3
        or not all(isinstance(i, int) and not isinstance(i, bool) and 1 <= i <= 247 for i in ids)
    ):
        raise ConfigError("motors.slave_ids", "three distinct Modbus ids in 1..247")
    cpr = m.integer("counts_per_rev", 0)
    if cpr not in (4096, 8192, 16384):
        raise ConfigError("motors.counts_per_rev", "must be 4096, 8192 or 16384 (options register bits 12-15)")
    mot = MotorConfig(
        m.integer("baudrate", 0),
        m.string("parity", choices=("N", "E", "O")),
        m.integer("bytesize", 4),
        m.integer("stopbits", 0),
        float(m.number("timeout_s", 0)),
        m.integer("retries", -1),
        (ids[0], ids[1], ids[2]),
        float(m.number("gear_ratio", 0)),
        cpr,
        float(m.number("torque_max_mNm", 0)),
        float(m.number("quick_stop_torque_mNm", 0)),
        float(m.number("speed_max_rpm", 0)),
        float(m.number("accel_max_rpm_s", 0)),
        float(m.number("full_torque_mNm", 0)),
        m.boolean("broadcast_quick_stop", default=False),
        float(m.number("jerk_max_rpm_s2", 0, default=MotorConfig.jerk_max_rpm_s2)),
    )
    execution, servo = _execution(doc.sub("execution", {})), _servo(doc.sub("servo", {}))
    return DeviceConfig(str(doc.sub("meta").get("name", "device")), source, enc, mot, execution, servo)


def _encoders(e: Fields) -> EncoderConfig:
    """The [encoders] table: the line, the rate, the calibration."""
    sign = e.array("sign", (4,), "a list of 4")
    zero = e.array("zero_counts", (4,), "a list of 4")
    home = e.array("home_deg", (4,), "a list of 4")
    if not np.all(np.isin(sign, (-1, 1))):
        raise ConfigError("encoders.sign", "each sign must be +1 or -1")
    if not np.all((zero >= 0) & (zero < 4096) & (zero == np.round(zero))):
        raise ConfigError("encoders.zero_counts", "counts must be integers 0..4095")
    cal = EncoderCalibration(
        tuple(int(x) for x in sign), tuple(int(x) for x in zero), tuple(math.radians(h) for h in home)
    )
    enc = EncoderConfig(
        e.integer("baudrate", 0), float(e.number("rate_hz", 0)), cal, float(e.number("stale_after_s", 0))
    )
    return enc


def _execution(x: Fields) -> ExecutionConfig:
    """The [execution] table: the monitor's tube, the stream, the hand-back."""
    default = ExecutionConfig()
    return ExecutionConfig(
        float(x.number("tube_limit_deg", 0, 5, default=default.tube_limit_deg)),
        float(x.number("tube_window_s", 0, 1, default=default.tube_window_s)),
        float(x.number("stream_hz", 1, 1000, default=default.stream_hz)),
        float(x.number("blend_deg", 0, 10, default=default.blend_deg)),
        x.boolean("hand_back", default=default.hand_back),
        float(x.number("torque_limit_hold_s", 0, 10, default=default.torque_limit_hold_s)),
    )


def _servo(sv: Fields) -> ServoConfig:
    """The [servo] table: the drives' servo loop, as the prediction models it."""
    dflt = ServoConfig()
    return ServoConfig(
        *(float(sv.number(name, 0, default=getattr(dflt, name))) for name in ServoConfig.__dataclass_fields__)
    )


def load_device(path: str | Path | None = None) -> DeviceConfig:
    p = Path(path) if path is not None else default_device_path()
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError("<file>", f"cannot read {p}: {exc.strerror}") from None
    return parse_device(text, str(p))
