"""`qspm up`: a Zenoh router (zenoh-python, router mode) on 127.0.0.1, the simulated device and
every service as its own process, until Ctrl-C (or SIGTERM), then all of it stopped.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from services.common import Keys, load_config, zenoh_config

SERVICES = ("encoder", "motor", "planner", "recorder")
MODULES = {
    "encoder": "services.encoder_service",
    "motor": "services.motor_service",
    "planner": "services.planner_service",
    "recorder": "services.recorder",
}


@dataclass
class Stack:
    endpoint: str
    dev: str
    ports_file: Path
    record_file: Path | None
    procs: dict[str, subprocess.Popen] = field(default_factory=dict)


def _spawn(name: str, argv: list[str], env: dict, log_dir: Path) -> subprocess.Popen:
    log = open(log_dir / f"{name}.log", "wb")  # noqa: SIM115 - closed with the process
    return subprocess.Popen(argv, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)


def up(
    start_deg: list[float] | None,
    port: int = 7447,
    config: str | None = None,
    record: Path | None = None,
    announce=print,
    stop: threading.Event | None = None,
    ready: threading.Event | None = None,
    timeout_s: float = 90.0,
    device: str | None = None,
) -> int:
    """Run the whole stack until `stop` (or a signal). Returns an exit code."""
    cfg = load_config(config)
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    run_dir = Path(tempfile.mkdtemp(prefix="qspm-up-"))
    endpoint = f"tcp/127.0.0.1:{port}"
    ports_file = run_dir / "ports.json"
    env = dict(os.environ, QSPM_CONNECT=endpoint, QSPM_PORTS=str(ports_file), QSPM_DEV=cfg.dev)
    if config:
        env["QSPM_CONFIG"] = str(config)
    if device:
        env["QSPM_DEVICE"] = device
    stack = Stack(endpoint, cfg.dev, ports_file, record)
    router = zenoh.open(zenoh_config(cfg, mode="router", listen=[endpoint]))
    try:
        sim = [sys.executable, "-m", "qspm", "--quiet", "sim", "--ports", str(ports_file)]
        if start_deg is not None:
            sim += ["--start", *(str(x) for x in start_deg)]
        if device:
            sim += ["--device", device]
        stack.procs["sim"] = _spawn("sim", sim, env, run_dir)
        for name in SERVICES:
            argv = [sys.executable, "-m", MODULES[name]]
            if name == "recorder":
                argv += ["--out", str(record or run_dir / "session.mcap")]
            stack.procs[name] = _spawn(name, argv, env, run_dir)
        keys = Keys(cfg.dev)
        t0 = time.monotonic()
        alive: set[str] = set()
        while alive != set(SERVICES):
            for r in router.liveliness().get(keys.alive("*"), timeout=1.0):
                if r.ok is not None:
                    alive.add(str(r.ok.key_expr).rsplit("/", 1)[-1])
            dead = [n for n, p in stack.procs.items() if p.poll() is not None]
            if dead:
                announce(f"qspm up: {', '.join(dead)} exited; logs in {run_dir}")
                return 1
            if time.monotonic() - t0 > timeout_s or stop.is_set():
                announce(f"qspm up: services not all up after {timeout_s} s ({sorted(alive)}); logs in {run_dir}")
                return 1
            time.sleep(0.1)
        announce(
            f"qspm up: router {endpoint}, device {cfg.dev}; sim + {', '.join(SERVICES)} running "
            f"(pids {', '.join(f'{n}={p.pid}' for n, p in stack.procs.items())}); logs in {run_dir}; Ctrl-C stops"
        )
        if ready is not None:
            ready.set()
        while not stop.is_set():
            dead = [n for n, p in stack.procs.items() if p.poll() is not None]
            if dead:
                announce(f"qspm up: {', '.join(dead)} exited; stopping (logs in {run_dir})")
                return 1
            stop.wait(0.2)
        return 0
    finally:
        for p in stack.procs.values():  # services first, then the device, then the router
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in stack.procs.values():
            try:
                p.wait(timeout=8)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)
        router.close()
