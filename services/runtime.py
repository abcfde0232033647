"""What every qspm service shares: its command line, the Zenoh session, its lifecycle.

A service is "open, declare, serve, close" (the zenoh-python examples' shape): `service_main`
parses the flags the zenoh-python examples take (`-c/--zenoh-config`, `--mode`, `--connect`,
`--listen`) plus ours (`--config`, `--dev`, `--device`, `--geometry`), loads the one
configuration (services/config.py), lets the service load what it needs, opens the session,
declares the liveliness token `qspm/{dev}/alive/{name}` (which means "ready"), serves until
SIGTERM/SIGINT, and always closes the session. Each step is a JSON log line on stderr.
"""

from __future__ import annotations

import argparse
import json
import queue
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path

import zenoh

from schemas.fields import FieldError
from services.config import StackConfig, add_config_flags, config_from_args
from services.keys import Keys
from services.log import EventLog

Serve = Callable[[zenoh.Session, threading.Event], None]


def zenoh_config(cfg: StackConfig, mode: str | None = None, listen: list[str] | None = None) -> zenoh.Config:
    """The session config: the JSON5 file if one is named, then our keys over it."""
    z = cfg.zenoh
    c = zenoh.Config.from_file(z.config_file) if z.config_file else zenoh.Config()
    mode = mode or z.mode
    c.insert_json5("mode", json.dumps(mode))
    if mode != "router" and z.connect:
        c.insert_json5("connect/endpoints", json.dumps(list(z.connect)))
    if listen or z.listen:
        c.insert_json5("listen/endpoints", json.dumps(list(listen or z.listen)))
    c.insert_json5("scouting/multicast/enabled", "false")  # services find the router by its endpoint
    c.insert_json5("transport/link/tx/lease", str(z.lease_ms))
    return c


def drain(q: queue.Queue) -> list:
    """Everything waiting in a queue, taken out now, in order (an e-stop voids what was
    queued before it)."""
    out = []
    while True:
        try:
            out.append(q.get_nowait())
        except queue.Empty:
            return out


def device_port(cfg: StackConfig, face: str, wait_s: float = 30.0) -> str:
    """The port of one of the device's lines ("encoder" or "modbus"): the configured one, else
    the ports file `qspm sim` writes (waited for)."""
    explicit = cfg.encoder_port if face == "encoder" else cfg.modbus_port
    return explicit or read_ports(cfg.ports_file, wait_s)[face]


def read_ports(path: str, wait_s: float = 30.0) -> dict:
    """The device's port paths (written by `qspm sim`), waiting for the file to appear."""
    t0 = time.monotonic()
    while True:
        try:
            return json.loads(Path(path).read_text())
        except (OSError, ValueError):
            if time.monotonic() - t0 > wait_s:
                raise FileNotFoundError(f"no ports file at {path}") from None
            time.sleep(0.1)


def run_service(name: str, cfg: StackConfig, serve: Serve, log: EventLog) -> None:
    """Open a session, declare the liveliness token, serve until signalled, close."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    session = zenoh.open(zenoh_config(cfg))
    try:
        token = session.liveliness().declare_token(Keys(cfg.dev).alive(name))
        log("ready", token=Keys(cfg.dev).alive(name))
        try:
            serve(session, stop)
        finally:
            token.undeclare()
    finally:
        session.close()
        log("stopped")


def service_main(
    name: str,
    description: str,
    make_serve: Callable[[StackConfig, argparse.Namespace, EventLog], Serve],
    argv: list[str] | None = None,
    extra_args: Callable[[argparse.ArgumentParser], None] | None = None,
) -> int:
    """The console entry every service shares. `make_serve(cfg, args, log)` loads what the
    service needs (before the liveliness token says it is up) and returns its serve()."""
    prog = f"qspm-{name}" if name == "recorder" else f"qspm-{name}-service"  # as the console entries
    ap = argparse.ArgumentParser(prog=prog, description=description)
    add_config_flags(ap)
    if extra_args is not None:
        extra_args(ap)
    args = ap.parse_args(argv)
    log = EventLog(name)
    try:
        cfg = config_from_args(args)
        log("start", config=cfg.source, dev=cfg.dev, connect=list(cfg.zenoh.connect), mode=cfg.zenoh.mode,
            device=cfg.device_file or "<built-in>", geometry=cfg.geometry_file or "<built-in>")  # fmt: skip
        serve = make_serve(cfg, args, log)
    except FieldError as exc:  # the stack, device or geometry file: the message names the field
        log("config_error", error=str(exc))
        return 2
    run_service(name, cfg, serve, log)
    return 0

