"""Device configuration (TOML): serial links, encoder calibration, motor bus and limits.

Validated at load, naming the bad field, like the geometry file.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from drivers.encoder_protocol import EncoderCalibration


class ConfigError(ValueError):
    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"device config field '{field}': {message}")
        self.field = field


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

    @property
    def joint_speed_max(self) -> float:
        """rad/s at the joint (10 rpm / g_r = 6.90 deg/s)."""
        return self.speed_max_rpm * 2 * math.pi / 60 / self.gear_ratio

    @property
    def joint_accel_max(self) -> float:
        """rad/s^2 at the joint (190 rpm/s / g_r = 131.1 deg/s^2)."""
        return self.accel_max_rpm_s * 2 * math.pi / 60 / self.gear_ratio


@dataclass(frozen=True)
class DeviceConfig:
    name: str
    source: str
    encoders: EncoderConfig
    motors: MotorConfig


def default_device_path() -> Path:
    return Path(str(resources.files("drivers") / "data" / "device_sim.toml"))


def _num(t: dict, key: str, prefix: str, lo: float | None = None, integer: bool = False) -> float:
    if key not in t:
        raise ConfigError(prefix + key, "missing")
    v = t[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or (integer and not isinstance(v, int)):
        raise ConfigError(prefix + key, f"expected a finite {'integer' if integer else 'number'}, got {v!r}")
    if lo is not None and v <= lo:
        raise ConfigError(prefix + key, f"must be > {lo}, got {v}")
    return v


def _list(t: dict, key: str, prefix: str, n: int) -> list:
    v = t.get(key)
    if not isinstance(v, list) or len(v) != n:
        raise ConfigError(prefix + key, f"expected a list of {n}")
    return v


def parse_device(text: str, source: str = "<string>") -> DeviceConfig:
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("<file>", f"not valid TOML: {exc}") from None
    if doc.get("meta", {}).get("schema_version") != 1:
        raise ConfigError("meta.schema_version", "expected 1")
    e = doc.get("encoders")
    m = doc.get("motors")
    if not isinstance(e, dict):
        raise ConfigError("encoders", "missing")
    if not isinstance(m, dict):
        raise ConfigError("motors", "missing")
    try:
        cal = EncoderCalibration(
            tuple(int(s) for s in _list(e, "sign", "encoders.", 4)),
            tuple(int(z) for z in _list(e, "zero_counts", "encoders.", 4)),
            tuple(math.radians(float(h)) for h in _list(e, "home_deg", "encoders.", 4)),
        )
    except (TypeError, ValueError) as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError("encoders", str(exc)) from None
    enc = EncoderConfig(int(_num(e, "baudrate", "encoders.", 0, True)), _num(e, "rate_hz", "encoders.", 0), cal,
                        _num(e, "stale_after_s", "encoders.", 0))  # fmt: skip
    parity = m.get("parity")
    if parity not in ("N", "E", "O"):
        raise ConfigError("motors.parity", f"must be N, E or O, got {parity!r}")
    ids = _list(m, "slave_ids", "motors.", 3)
    if not all(isinstance(i, int) and 1 <= i <= 247 for i in ids) or len(set(ids)) != 3:
        raise ConfigError("motors.slave_ids", "three distinct Modbus ids in 1..247")
    cpr = int(_num(m, "counts_per_rev", "motors.", 0, True))
    if cpr not in (4096, 8192, 16384):
        raise ConfigError("motors.counts_per_rev", "must be 4096, 8192 or 16384 (options register bits 12-15)")
    mot = MotorConfig(
        int(_num(m, "baudrate", "motors.", 0, True)), parity, int(_num(m, "bytesize", "motors.", 4, True)),
        int(_num(m, "stopbits", "motors.", 0, True)), _num(m, "timeout_s", "motors.", 0),
        int(_num(m, "retries", "motors.", -1, True)), (ids[0], ids[1], ids[2]), _num(m, "gear_ratio", "motors.", 0),
        cpr, _num(m, "torque_max_mNm", "motors.", 0), _num(m, "quick_stop_torque_mNm", "motors.", 0),
        _num(m, "speed_max_rpm", "motors.", 0), _num(m, "accel_max_rpm_s", "motors.", 0),
        _num(m, "full_torque_mNm", "motors.", 0),
    )  # fmt: skip
    return DeviceConfig(str(doc["meta"].get("name", "device")), source, enc, mot)


def load_device(path: str | Path | None = None) -> DeviceConfig:
    p = Path(path) if path is not None else default_device_path()
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError("<file>", f"cannot read {p}: {exc.strerror}") from None
    return parse_device(text, str(p))
