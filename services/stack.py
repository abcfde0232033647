"""`qspm up`: a Zenoh router (zenoh-python, router mode) on 127.0.0.1, the simulated device and
every service as its own process, until Ctrl-C (or SIGTERM), then all of it stopped.

Every child gets the same configuration through the environment (services/config.py), so
the simulator and the services read the same device and geometry files. Readiness is the
services' liveliness tokens. One host is one failure domain: when any process dies, the
stack reports which one and its last log line, and stops (the motor service disables the
drives as it goes); the container deployment restarts services instead.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
from dataclasses import replace
from pathlib import Path

import zenoh

from services.client import wait_ready
from services.config import StackConfig, env_for_children, load_config
from services.keys import Keys
from services.runtime import zenoh_config

SERVICES = ("encoder", "motor", "planner", "orchestrator", "recorder")
MODULES = {
    "encoder": "services.encoder_service",
    "motor": "services.motor_service",
    "planner": "services.planner_service",
    "orchestrator": "services.orchestrator_service",
    "recorder": "services.recorder",
}


def _spawn(name: str, argv: list[str], env: dict, log_dir: Path) -> subprocess.Popen:
    log = open(log_dir / f"{name}.log", "wb")  # noqa: SIM115 - closed with the process
    return subprocess.Popen(argv, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)


def last_log_line(log_dir: Path, name: str) -> str:
    """The last line a process wrote (its last JSON event, or a traceback's last line)."""
    try:
        lines = (log_dir / f"{name}.log").read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return lines[-1] if lines else ""


def _why(log_dir: Path, name: str, proc: subprocess.Popen) -> str:
    code = proc.returncode
    how = f"killed by signal {-code}" if code is not None and code < 0 else f"exit code {code}"
    return f"{name} ({how}): {last_log_line(log_dir, name) or 'no output'}"


def _spawn_all(procs: dict, cfg: StackConfig, env: dict, run_dir: Path, start_deg, record: Path | None) -> None:
    """The simulated device, then every service, each its own process logging to run_dir."""
    sim = [sys.executable, "-m", "qspm", "--quiet", "sim", "--ports", cfg.ports_file]
    if start_deg is not None:
        sim += ["--start", *(str(x) for x in start_deg)]
    procs["sim"] = _spawn("sim", sim, env, run_dir)
    for name in SERVICES:
        argv = [sys.executable, "-m", MODULES[name]]
        if name == "recorder":
            argv += ["--out", str(record or run_dir / "session.mcap")]
        procs[name] = _spawn(name, argv, env, run_dir)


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
    geometry: str | None = None,
) -> int:
    """Run the whole stack until `stop` (or a signal). Returns an exit code.

    One stack's whole life (start, wait for readiness, watch, stop) in one try/finally, so
    every way out stops every process: kept in one function on purpose."""
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    run_dir = Path(tempfile.mkdtemp(prefix="qspm-up-"))
    endpoint = f"tcp/127.0.0.1:{port}"
    flags = {"zenoh.connect": [endpoint], "device.ports_file": str(run_dir / "ports.json"),
             "device.device_config": device, "device.geometry": geometry}  # fmt: skip
    cfg: StackConfig = load_config(config, flags=flags)
    env = dict(os.environ, **env_for_children(cfg))
    procs: dict[str, subprocess.Popen] = {}
    router = zenoh.open(zenoh_config(replace(cfg, zenoh=replace(cfg.zenoh, mode="router")), listen=[endpoint]))
    try:
        _spawn_all(procs, cfg, env, run_dir, start_deg, record)
        def dead() -> list[str]:
            return [n for n, p in procs.items() if p.poll() is not None]

        up_now = wait_ready(router, Keys(cfg.dev), SERVICES, timeout_s, give_up=lambda: bool(dead()) or stop.is_set())
        if dead():
            announce("qspm up: " + "; ".join(_why(run_dir, n, procs[n]) for n in dead()) + f" (logs in {run_dir})")
            return 1
        if not set(SERVICES) <= up_now:
            announce(f"qspm up: services not all up after {timeout_s} s ({sorted(up_now)}); logs in {run_dir}")
            return 1
        announce(json.dumps({"event": "running", "router": endpoint, "device": cfg.dev, "logs": str(run_dir),
                             "pids": {n: p.pid for n, p in procs.items()}}))  # fmt: skip
        announce(f"qspm up: router {endpoint}, device {cfg.dev}; sim + {', '.join(SERVICES)} running; "
                 f"logs in {run_dir}; Ctrl-C stops")  # fmt: skip
        if ready is not None:
            ready.set()
        while not stop.is_set():
            if dead():
                announce("qspm up: " + "; ".join(_why(run_dir, n, procs[n]) for n in dead()) + f"; stopping (logs in {run_dir})")
                return 1
            stop.wait(0.2)
        return 0
    finally:
        for p in procs.values():  # services first, then the device, then the router
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs.values():
            try:
                p.wait(timeout=8)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)
        router.close()
