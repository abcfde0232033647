"""The stack as containers (docker/compose.yaml, the viz profile included) for a benchmark:
built, started on a host port with a lab's certificates, its logs kept, taken down."""

from __future__ import annotations

import subprocess
from dataclasses import replace
from pathlib import Path

from services import client
from services.config import load_config, with_endpoint
from services.keys import Keys
from services.stack import SERVICES

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "docker" / "compose.yaml"
REALTIME = ROOT / "docker" / "compose.realtime.yaml"  # with a real-time budget for Docker's cgroup
DOCKER_RT_BUDGET = Path("/sys/fs/cgroup/cpu/docker/cpu.rt_runtime_us")
REALTIME_NEEDS_US = 950_000  # the overlay's budgets together (docker/realtime-budget.sh)


def realtime_budget_us() -> int:
    """Docker's cgroup's real-time budget (µs per second; 0 where there is none, or cgroup v2)."""
    try:
        return int(DOCKER_RT_BUDGET.read_text())
    except (OSError, ValueError):
        return 0


CONTAINERS = (*SERVICES, "router", "sim", "viz")


class Compose:
    """`with Compose(port, certs, logs) as stack:` the deployment up and ready, as a lab runs
    it; once stopped, each container's log in `logs`."""

    def __init__(self, port: int, certs: Path, logs: Path, project: str = "qspmsoak") -> None:
        self.port, self.certs, self.logs, self.project = port, certs, logs, project
        self.keys = Keys("qspm1")
        self.viz = f"ws://127.0.0.1:{port + 1}"
        self.cfg = with_endpoint(load_config(), f"tls/127.0.0.1:{port}")
        self.cfg = replace(self.cfg, security=replace(self.cfg.security, certs=str(certs)))
        self.env: dict[str, str] = {}
        self.realtime = realtime_budget_us() >= REALTIME_NEEDS_US  # else the services fall back to nice

    def _compose(self, *args: str, timeout: float = 180, check: bool = True) -> subprocess.CompletedProcess:
        files = [COMPOSE, REALTIME] if self.realtime else [COMPOSE]
        argv = [
            "docker-compose",
            "-p",
            self.project,
            *(x for f in files for x in ("-f", str(f))),
            "--profile",
            "viz",
            *args,
        ]
        proc = subprocess.run(argv, env=self.env, capture_output=True, text=True, timeout=timeout)
        if check and proc.returncode != 0:
            raise RuntimeError(f"docker-compose {' '.join(args)}: {proc.stderr[-2000:]}")
        return proc

    def __enter__(self) -> Compose:
        build = subprocess.run([str(ROOT / "docker" / "build.sh")], capture_output=True, text=True, timeout=3600)
        if build.returncode != 0:
            raise RuntimeError(f"docker/build.sh failed: {build.stderr[-2000:]}")
        image = build.stdout.strip().splitlines()[-1]
        self.env = {
            "QSPM_IMAGE": image,
            "QSPM_ROUTER_PORT": str(self.port),
            "QSPM_VIZ_PORT": str(self.port + 1),
            "QSPM_CERTS_DIR": str(self.certs),
            "PATH": "/usr/local/bin:/usr/bin:/bin",
        }
        self._compose("up", "-d")
        try:
            session = client.open_session(
                replace(self.cfg, security=replace(self.cfg.security, principal="operator-soak")), wait_s=60
            )
            try:
                up = client.wait_ready(session, self.keys, SERVICES, 120)
            finally:
                session.close()
            if not set(SERVICES) <= up:
                raise RuntimeError(f"the containers did not come up: {sorted(up)} of {SERVICES}")
        except BaseException:
            self.__exit__()
            raise
        return self

    def _keep_logs(self, folder: Path) -> None:
        """Each container's log (the services log on stderr) as folder/<service>.log."""
        folder.mkdir(parents=True, exist_ok=True)
        for name in CONTAINERS:
            got = subprocess.run(
                ["docker", "logs", f"{self.project}_{name}_1"], capture_output=True, text=True, timeout=60
            )
            lines = [ln for ln in (got.stdout + got.stderr).splitlines() if ln.startswith("{")]
            (folder / f"{name}.log").write_text("\n".join(lines) + "\n")

    def __exit__(self, *exc) -> None:
        self._compose("stop", "-t", "10", check=False, timeout=180)  # (the motor logs its feed as it stops)
        try:
            self._keep_logs(self.logs)
        finally:
            self._compose("down", "-v", "-t", "10", check=False, timeout=180)
