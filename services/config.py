"""One configuration path for every process: the stack file, the device file, the geometry file.

Precedence, for every value: the file < the environment < command-line flags. The stack
TOML (`services/data/stack.toml`, or `--config` / `QSPM_CONFIG`) names the device and
geometry files; `load` resolves all three into typed structs, so the simulator, the encoder,
motor, planner and orchestrator services and the CLI all read the same numbers. A bad value
is a `ConfigError` naming the file's field (`stack config field 'motors.watchdog_s': ...`).

Environment: QSPM_CONNECT (comma-separated endpoints), QSPM_ZENOH_MODE, QSPM_ZENOH_CONFIG
(a zenohd-format JSON5 file), QSPM_DEV, QSPM_PORTS, QSPM_ENCODER_PORT, QSPM_MODBUS_PORT,
QSPM_DEVICE, QSPM_GEOMETRY, QSPM_CERTS, QSPM_PRINCIPAL.

Security follows the endpoint: a `tls/...` endpoint is TLS with mutual authentication, with
the certificates in `security.certs` (`qspm certs init`; default ~/.config/qspm/certs), the
process presenting `{principal}.pem` (a service: qspm-{service}; a client: `security.principal`,
default operator-local). A `tcp/...` endpoint is plain and unauthenticated (`--insecure`).

The device's two lines are named by `device.encoder_port` / `device.modbus_port` (a device
path such as /dev/ttyACM0, or socket://host:port for a serial-to-TCP bridge or the
simulated device in another container); where they are empty, by the ports file `qspm sim`
writes.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Mapping
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path

from schemas.fields import FieldError, Fields, parse_toml

ZENOH_MODES = ("client", "peer", "router")


class ConfigError(FieldError):
    kind = "stack config"


@dataclass(frozen=True)
class ZenohSettings:
    mode: str
    connect: tuple[str, ...]
    listen: tuple[str, ...]
    lease_ms: int
    config_file: str  # zenohd-format JSON5 base config; "" = none

    @property
    def tls(self) -> bool:
        """Whether this session speaks TLS (security follows the endpoints' scheme)."""
        return any(e.startswith("tls/") for e in (*self.connect, *self.listen))


@dataclass(frozen=True)
class SecuritySettings:
    certs: str  # the directory `qspm certs init` wrote
    principal: str  # whose certificate a client presents (services present their own)


@dataclass(frozen=True)
class StackConfig:
    zenoh: ZenohSettings
    security: SecuritySettings
    dev: str
    ports_file: str
    encoder_port: str  # "" = from the ports file
    modbus_port: str  # "" = from the ports file
    device_file: str  # "" = the built-in simulated device
    geometry_file: str  # "" = the built-in stand-in geometry
    state_hz: float
    watchdog_s: float
    reset_timeout_s: float
    plan_timeout_s: float
    source: str


# (environment variable, dotted field): the one table of overrides, shared by env and flags.
ENV_FIELDS = {
    "QSPM_CONNECT": "zenoh.connect",
    "QSPM_ZENOH_MODE": "zenoh.mode",
    "QSPM_ZENOH_CONFIG": "zenoh.config_file",
    "QSPM_DEV": "device.name",
    "QSPM_PORTS": "device.ports_file",
    "QSPM_ENCODER_PORT": "device.encoder_port",
    "QSPM_MODBUS_PORT": "device.modbus_port",
    "QSPM_DEVICE": "device.device_config",
    "QSPM_GEOMETRY": "device.geometry",
    "QSPM_CERTS": "security.certs",
    "QSPM_PRINCIPAL": "security.principal",
}


def add_config_flags(ap: argparse.ArgumentParser) -> None:
    """The configuration flags every service takes (highest precedence)."""
    add_zenoh_flags(ap)
    ap.add_argument("--device", metavar="FILE", help="device config TOML (env QSPM_DEVICE)")
    ap.add_argument("--geometry", metavar="FILE", help="geometry TOML (env QSPM_GEOMETRY)")


def add_zenoh_flags(ap: argparse.ArgumentParser) -> None:
    """How a process reaches the stack: the stack file and the zenoh-python examples' flags
    (clients of the CLI take these; `qspm --geometry` stays the CLI's own)."""
    ap.add_argument("--config", help="stack TOML (default: built-in; env QSPM_CONFIG)")
    ap.add_argument(
        "-c", "--zenoh-config", metavar="FILE", help="zenohd-format JSON5 session config (env QSPM_ZENOH_CONFIG)"
    )
    ap.add_argument("--mode", choices=("client", "peer", "router"), help="Zenoh session mode (default client)")
    ap.add_argument(
        "-e", "--connect", action="append", metavar="ENDPOINT", help="router endpoint, e.g. tcp/127.0.0.1:7447"
    )
    ap.add_argument("-l", "--listen", action="append", metavar="ENDPOINT", help="endpoint to listen on")
    ap.add_argument("--dev", help="device name in the keys qspm/{dev}/... (env QSPM_DEV)")
    ap.add_argument("--certs", metavar="DIR", help="certificates for tls/ endpoints (qspm certs init; env QSPM_CERTS)")
    ap.add_argument(
        "--as",
        dest="principal",
        metavar="NAME",
        help="whose certificate to present, e.g. operator-alice (env QSPM_PRINCIPAL)",
    )


def config_from_args(args: argparse.Namespace) -> StackConfig:
    g = lambda name: getattr(args, name, None)  # noqa: E731 - not every parser has every flag
    return load_config(
        g("config"),
        flags={
            "zenoh.config_file": g("zenoh_config"),
            "zenoh.mode": g("mode"),
            "zenoh.connect": g("connect"),
            "zenoh.listen": g("listen"),
            "device.name": g("dev"),
            "device.device_config": g("device"),
            "device.geometry": g("geometry"),
            "security.certs": g("certs"),
            "security.principal": g("principal"),
        },
    )


def default_certs_dir() -> Path:
    """Where `qspm up` keeps (and on first use makes) the lab's certificates."""
    return Path(os.environ.get("XDG_CONFIG_HOME") or Path.home() / ".config") / "qspm" / "certs"


def default_config_path() -> Path:
    return Path(str(resources.files("services") / "data" / "stack.toml"))


def _apply(doc: dict, field: str, value) -> None:
    table, key = field.split(".")
    doc.setdefault(table, {})[key] = value


def load_config(
    path: str | Path | None = None, env: Mapping[str, str] | None = None, flags: Mapping[str, object] | None = None
) -> StackConfig:
    """The stack config: file, then environment, then flags ({dotted field: value})."""
    env = os.environ if env is None else env
    p = Path(path or env.get("QSPM_CONFIG") or default_config_path())
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError("<file>", f"cannot read {p}: {exc.strerror}") from None
    doc = parse_toml(text, ConfigError)
    for var, field in ENV_FIELDS.items():
        if env.get(var):
            _apply(doc, field, env[var].split(",") if field == "zenoh.connect" else env[var])
    for field, value in (flags or {}).items():
        if value is not None:
            _apply(doc, field, list(value) if field in ("zenoh.connect", "zenoh.listen") else value)
    return _parse(doc, str(p))


def _parse(doc: dict, source: str) -> StackConfig:
    top = Fields(doc, "", ConfigError)
    z, d, m, r = top.sub("zenoh"), top.sub("device"), top.sub("motors", {}), top.sub("reset", {})
    pl, sec = top.sub("planner", {}), top.sub("security", {})
    zs = ZenohSettings(
        mode=z.string("mode", "client", ZENOH_MODES),
        connect=z.strings("connect", []),
        listen=z.strings("listen", []),
        lease_ms=z.integer("lease_ms", 0, default=1000),
        config_file=z.string("config_file", ""),
    )
    if zs.mode == "client" and not zs.connect and not zs.config_file:
        raise ConfigError("zenoh.connect", "a client needs at least one router endpoint")
    principal = sec.string("principal", "operator-local")
    if not principal or not all(c.isalnum() or c in "-_." for c in principal):
        raise ConfigError("security.principal", f"a principal is letters, digits, '-', '_' or '.', got {principal!r}")
    return StackConfig(
        zenoh=zs,
        security=SecuritySettings(certs=sec.string("certs", "") or str(default_certs_dir()), principal=principal),
        dev=_device_name(d),
        ports_file=d.string("ports_file", "qspm-sim-ports.json"),
        encoder_port=_port(d, "encoder_port"),
        modbus_port=_port(d, "modbus_port"),
        device_file=d.string("device_config", ""),
        geometry_file=d.string("geometry", ""),
        state_hz=float(m.number("state_hz", 0, 1000, default=20)),
        watchdog_s=float(m.number("watchdog_s", 0, 10, default=0.12)),
        reset_timeout_s=float(r.number("timeout_s", 0, default=120)),
        plan_timeout_s=float(pl.number("timeout_s", 0, 60.001, default=2.0)),
        source=source,
    )


def _port(d: Fields, name: str) -> str:
    port = d.string(name, "")
    if port.startswith("socket://"):
        host, _, tcp = port.removeprefix("socket://").rpartition(":")
        if not host or not tcp.isdigit() or not 0 < int(tcp) < 65536:
            raise ConfigError(f"device.{name}", f"a TCP port is socket://HOST:PORT, got {port!r}")
    elif port and not port.startswith("/"):
        raise ConfigError(f"device.{name}", f"a device path (/dev/...) or socket://HOST:PORT, got {port!r}")
    return port


def _device_name(d: Fields) -> str:
    name = d.string("name", "qspm1")
    if not name or any(c in name for c in "/*$?# "):
        raise ConfigError("device.name", f"a device name is one Zenoh key chunk (no / * $ ? # or spaces), got {name!r}")
    return name


@dataclass(frozen=True)
class Loaded:
    """Everything a process needs, from one stack config."""

    stack: StackConfig
    device: object  # drivers.config.DeviceConfig
    geometry: object  # planner.geometry.Geometry


def load_device_and_geometry(cfg: StackConfig) -> Loaded:
    """The device and geometry files the stack config names (errors name their fields)."""
    from drivers.config import load_device
    from planner.geometry import load_geometry

    return Loaded(cfg, load_device(cfg.device_file or None), load_geometry(cfg.geometry_file or None))


def with_endpoint(cfg: StackConfig, endpoint: str) -> StackConfig:
    """The same config, connecting to one router endpoint (tests, benchmarks, `qspm up`)."""
    return replace(cfg, zenoh=replace(cfg.zenoh, connect=(endpoint,)))


def env_for_children(cfg: StackConfig) -> dict[str, str]:
    """Environment that makes a child process load exactly this configuration."""
    out = {
        "QSPM_CONFIG": cfg.source,
        "QSPM_CONNECT": ",".join(cfg.zenoh.connect),
        "QSPM_DEV": cfg.dev,
        "QSPM_PORTS": cfg.ports_file,
        "QSPM_ENCODER_PORT": cfg.encoder_port,
        "QSPM_MODBUS_PORT": cfg.modbus_port,
        "QSPM_DEVICE": cfg.device_file,
        "QSPM_GEOMETRY": cfg.geometry_file,
        "QSPM_CERTS": cfg.security.certs,
        "QSPM_PRINCIPAL": cfg.security.principal,
    }
    if cfg.zenoh.config_file:
        out["QSPM_ZENOH_CONFIG"] = cfg.zenoh.config_file
    return {k: v for k, v in out.items() if v}  # "" means the built-in file: say nothing
