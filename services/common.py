"""What every qspm service shares: configuration, the Zenoh session, key names, lifecycle.

A service is "open, declare, serve, close" (the zenoh-python examples' shape): `run_service`
opens a client session to the router, declares the liveliness token, calls the service's
`serve(stop)` until SIGTERM/SIGINT, and always closes the session.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import zenoh


@dataclass(frozen=True)
class StackConfig:
    mode: str
    connect: tuple[str, ...]
    lease_ms: int
    dev: str
    ports_file: str
    device_config: str
    geometry: str
    state_hz: float
    watchdog_s: float
    reset_timeout_s: float
    source: str


def default_config_path() -> Path:
    return Path(str(resources.files("services") / "data" / "stack.toml"))


def load_config(path: str | Path | None = None) -> StackConfig:
    p = Path(path or os.environ.get("QSPM_CONFIG") or default_config_path())
    doc = tomllib.loads(p.read_text())
    z, d, m, r = doc["zenoh"], doc["device"], doc["motors"], doc["reset"]
    connect = os.environ.get("QSPM_CONNECT")
    return StackConfig(
        mode=str(z.get("mode", "client")),
        connect=tuple(connect.split(",")) if connect else tuple(z["connect"]),
        lease_ms=int(z.get("lease_ms", 1000)),
        dev=os.environ.get("QSPM_DEV", d.get("name", "qspm1")),
        ports_file=os.environ.get("QSPM_PORTS", d.get("ports_file", "qspm-sim-ports.json")),
        device_config=d.get("device_config", ""),
        geometry=os.environ.get("QSPM_GEOMETRY", d.get("geometry", "")),
        state_hz=float(m.get("state_hz", 20)),
        watchdog_s=float(m.get("watchdog_s", 0.1)),
        reset_timeout_s=float(r.get("timeout_s", 120)),
        source=str(p),
    )


def zenoh_config(cfg: StackConfig, mode: str | None = None, listen: list[str] | None = None) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode or cfg.mode))
    if (mode or cfg.mode) != "router":
        c.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    if listen:
        c.insert_json5("listen/endpoints", json.dumps(listen))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("transport/link/tx/lease", str(cfg.lease_ms))
    return c


class Keys:
    """The SPEC 4 key names for one device."""

    def __init__(self, dev: str) -> None:
        base = f"qspm/{dev}"
        self.base = base
        self.encoders_js = f"{base}/encoders/measured_js"
        self.arm_cp = f"{base}/arm/measured_cp"
        self.motors_js = f"{base}/motors/measured_js"
        self.operating_state = f"{base}/motors/operating_state"
        self.state_command = f"{base}/motors/state_command"
        self.move_jp = f"{base}/motors/move_jp"
        self.servo_jf = f"{base}/motors/servo_jf"
        self.plan = f"{base}/planner/plan"
        self.reset = f"{base}/reset"
        self.reset_status = f"{base}/reset/status"
        self.estop = f"{base}/estop"
        self.all = f"{base}/**"

    def alive(self, service: str) -> str:
        return f"{self.base}/alive/{service}"


def run_service(name: str, cfg: StackConfig, serve: Callable[[zenoh.Session, threading.Event], None]) -> None:
    """Open a client session, declare the liveliness token, serve until signalled, close."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    session = zenoh.open(zenoh_config(cfg))
    try:
        token = session.liveliness().declare_token(Keys(cfg.dev).alive(name))
        try:
            serve(session, stop)
        finally:
            token.undeclare()
    finally:
        session.close()


def read_ports(path: str, wait_s: float = 30.0) -> dict:
    """The device's port paths (written by `qspm sim`), waiting for the file to appear."""
    import time

    t0 = time.monotonic()
    while True:
        try:
            return json.loads(Path(path).read_text())
        except (OSError, ValueError):
            if time.monotonic() - t0 > wait_s:
                raise FileNotFoundError(f"no ports file at {path}") from None
            time.sleep(0.1)


def service_main(name: str, description: str, make_serve, argv: list[str] | None = None, extra_args=None) -> None:
    """The console entry every service shares: `--config`, then open/declare/serve/close.
    `name` is also the liveliness token's last segment (qspm/{dev}/alive/{name}).

    `make_serve(cfg, args)` builds the service (loading what it needs before the liveliness
    token says it is up) and returns its `serve(session, stop)`."""
    import argparse

    prog = f"qspm-{name}" if name == "recorder" else f"qspm-{name}-service"  # as the console entries
    ap = argparse.ArgumentParser(prog=prog, description=description)
    ap.add_argument("--config", help="stack TOML (default: built-in; env QSPM_CONFIG)")
    if extra_args is not None:
        extra_args(ap)
    args = ap.parse_args(argv)
    cfg = load_config(args.config)
    run_service(name, cfg, make_serve(cfg, args))
