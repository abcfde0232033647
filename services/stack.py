"""`qspm up`: a Zenoh router (`qspm-router`) on 127.0.0.1, the simulated device and every
service as its own process, until Ctrl-C (or SIGTERM), then all of it stopped.

Secure by default: the router listens on `tls/127.0.0.1:PORT` with mutual TLS and the access
control of the certificates directory (services/access.py); the first `qspm up` with no
certificates makes them (`qspm certs init`, into ~/.config/qspm/certs). `insecure=True`
(`qspm up --insecure`) listens on plain `tcp/` for local development and says so loudly.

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

from services.client import open_session, wait_ready
from services.config import StackConfig, env_for_children, load_config
from services.keys import Keys
from services.log import read_events
from services.signals import stop_on_signals

INSECURE_WARNING = ("qspm up: INSECURE: plain TCP, no authentication, no access control: any process that reaches "
                    "{endpoint} can move the device (development only; drop --insecure for TLS)")  # fmt: skip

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


def ensure_certs(certs: Path, announce) -> None:
    """The lab's certificates, made on first use (an operator and an observer named `local`).
    A directory that holds part of a lab (a CA without its access control, or the other way
    round) is never overwritten: a new CA would silently invalidate every certificate the
    old one signed, on this host and on the lab's others. That is a CertificateError."""
    from services import certs as lab_certs
    from services.access import ACL_FILE
    from services.runtime import CertificateError

    lab = [certs / "ca.pem", certs / "ca-key.pem", certs / ACL_FILE]
    if lab[0].exists() and lab[2].exists():
        return
    present = [f.name for f in lab if f.exists()]
    if present:
        missing = [f.name for f in lab if not f.exists()]
        raise CertificateError(str(certs), f"holds {', '.join(present)} but not {', '.join(missing)}: an incomplete lab,"
                               f" not replaced (qspm certs init {certs} --force makes a new CA, and every certificate"
                               " the old one signed must then be made again; or QSPM_CERTS=DIR elsewhere)")  # fmt: skip
    announce(f"qspm up: no certificates in {certs}; making a lab CA and one certificate per service there "
             "(qspm certs init)")  # fmt: skip
    lab_certs.init(certs, ["local"], ["local"], ["localhost", "127.0.0.1", "router"], force=True)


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
    insecure: bool = False,
    reset_rate_hz: float | None = None,
) -> int:
    """Run the whole stack until `stop` (or a signal). Returns an exit code.

    One stack's whole life (start, wait for readiness, watch, stop) in one try/finally, so
    every way out stops every process: kept in one function on purpose."""
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        stop_on_signals(stop)
    run_dir = Path(tempfile.mkdtemp(prefix="qspm-up-"))
    endpoint = f"{'tcp' if insecure else 'tls'}/127.0.0.1:{port}"
    flags = {"zenoh.connect": [endpoint], "device.ports_file": str(run_dir / "ports.json"),
             "device.device_config": device, "device.geometry": geometry}  # fmt: skip
    cfg: StackConfig = load_config(config, flags=flags)
    certs = Path(cfg.security.certs)
    router_argv = [sys.executable, "-m", "services.router", "--listen", endpoint]
    if reset_rate_hz is not None:
        router_argv += ["--reset-rate", str(reset_rate_hz)]
    if insecure:
        print(INSECURE_WARNING.format(endpoint=endpoint), file=sys.stderr, flush=True)
    else:
        ensure_certs(certs, announce)
        router_argv += ["--certs", str(certs)]
    env = dict(os.environ, **env_for_children(cfg))
    procs: dict[str, subprocess.Popen] = {"router": _spawn("router", router_argv, env, run_dir)}
    session = None
    try:
        # The supervisor's own session (readiness by liveliness) presents the router's certificate.
        supervisor = replace(cfg, security=replace(cfg.security, principal="qspm-router"))
        # Our router, not one that already listens there: its `ready` line first, then a session.
        while not read_events(run_dir / "router.log", "ready") and procs["router"].poll() is None and not stop.is_set():
            stop.wait(0.05)
        while session is None and procs["router"].poll() is None and not stop.is_set():
            try:
                session = open_session(supervisor, wait_s=0.5)
            except zenoh.ZError:
                pass
        if session is None:
            if stop.is_set():
                return 0
            announce(f"qspm up: {_why(run_dir, 'router', procs['router'])} (logs in {run_dir})")
            return 1
        _spawn_all(procs, cfg, env, run_dir, start_deg, record)

        def dead() -> list[str]:
            return [n for n, p in procs.items() if p.poll() is not None]

        up_now = wait_ready(session, Keys(cfg.dev), SERVICES, timeout_s, give_up=lambda: bool(dead()) or stop.is_set())
        if dead():
            announce("qspm up: " + "; ".join(_why(run_dir, n, procs[n]) for n in dead()) + f" (logs in {run_dir})")
            return 1
        if not set(SERVICES) <= up_now:
            announce(f"qspm up: services not all up after {timeout_s} s ({sorted(up_now)}); logs in {run_dir}")
            return 1
        announce(json.dumps({"event": "running", "router": endpoint, "device": cfg.dev, "logs": str(run_dir),
                             "tls": not insecure, "certs": None if insecure else str(certs),
                             "pids": {n: p.pid for n, p in procs.items()}}))  # fmt: skip
        how = "INSECURE (plain TCP)" if insecure else f"mutual TLS, access control, certificates in {certs}"
        announce(f"qspm up: router {endpoint} ({how}), device {cfg.dev}; sim + {', '.join(SERVICES)} running; "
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
        _stop([p for n, p in procs.items() if n != "router"])  # the services and the device first
        if session is not None:
            session.close()  # clients before the router (SPEC 7)
        _stop([procs["router"]])


def _stop(group: list[subprocess.Popen]) -> None:
    """SIGTERM to each, then wait; whoever does not stop in 8 s is killed."""
    for p in group:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in group:
        try:
            p.wait(timeout=8)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=5)
