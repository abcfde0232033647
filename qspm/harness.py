"""The running product as a test or a benchmark drives it: `qspm up` as a child process for
a `with` block (`Running`), what the stack publishes as it arrives (`Trace`), and one reset
through the client (`reset`). Everything goes through Zenoh as any client would."""

from __future__ import annotations

import json
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import zenoh

from schemas.messages import (
    ArmMeasuredCp,
    EncodersMeasuredJs,
    OperatingState,
    ResetStatus,
    decode,
    mime_of,
)
from services import client
from services.config import load_config, with_endpoint
from services.keys import Keys
from services.stack import SERVICES


class Running:
    """`qspm up` as a child process for the duration of a `with` block; yields a client session.

    Ready when every service's liveliness token is up (services.client.wait_ready)."""

    def __init__(
        self,
        port: int,
        start_deg=None,
        record: Path | None = None,
        cli_args: list[str] | None = None,
        up_args: list[str] | None = None,
        insecure: bool = True,
    ) -> None:
        self.port = port
        self.insecure = insecure  # the benchmarks' and tests' own stacks talk plain TCP unless asked
        self.start_deg = start_deg
        self.record = record
        self.cli_args = cli_args or []  # before `up`, e.g. --geometry FILE
        self.up_args = up_args or []  # after `up`, e.g. --device FILE
        self.info: dict = {}

    def __enter__(self) -> zenoh.Session:
        import subprocess

        argv = [sys.executable, "-m", "qspm", "--quiet", *self.cli_args, "up", "--port", str(self.port), *self.up_args]
        argv += ["--insecure"] if self.insecure else []
        if self.start_deg is not None:
            argv += ["--start", *(str(x) for x in self.start_deg)]
        if self.record is not None:
            argv += ["--record", str(self.record)]
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.cfg = with_endpoint(load_config(), f"{'tcp' if self.insecure else 'tls'}/127.0.0.1:{self.port}")
        if not self.insecure:  # the client presents the router's certificate (all rights), as `qspm up` does
            self.cfg = replace(self.cfg, security=replace(self.cfg.security, principal="qspm-router"))
        self.keys = Keys(self.cfg.dev)
        t0 = time.monotonic()
        try:
            self.session = client.open_session(self.cfg, wait_s=60.0)
        except zenoh.ZError:
            self.proc.kill()
            raise RuntimeError(f"no router on port {self.port}: {self.proc.communicate(timeout=10)[0]}") from None
        left = max(1.0, 120 - (time.monotonic() - t0))
        up = client.wait_ready(self.session, self.keys, SERVICES, left, give_up=lambda: self.proc.poll() is not None)
        if not set(SERVICES) <= up:
            self.__exit__()
            raise RuntimeError(f"the stack did not come up: {self.output()}")
        # `qspm up` announces itself in one JSON line (router, pids, log folder) once all are up.
        for _ in range(20):  # before it, notices such as the --insecure warning
            line = self.proc.stdout.readline()
            if line.startswith("{"):
                self.info = json.loads(line)
                break
        if not self.info:
            self.__exit__()
            raise RuntimeError(f"qspm up did not announce itself: {self.output()}")
        return self.session

    def output(self) -> str:
        """What `qspm up` printed (after it ended)."""
        return self.proc.stdout.read() if self.proc.poll() is not None and self.proc.stdout else ""

    def __exit__(self, *exc) -> None:
        import signal
        import subprocess

        self.session.close()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)


class Trace:
    """Encoder samples (t, q, theta2c), reset statuses and the latest motor state, as they arrive."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.lock = threading.Lock()
        self.samples: list[tuple[float, list[float], float, int]] = []  # (arrival, q, theta2c, encoder seq)
        self.last_sample_wall: float | None = None  # time.time() of the latest sample (log time stamps' clock)
        self.state: OperatingState | None = None
        self.tube_radius: dict[str, float] = {}
        self.tube_from: dict[str, float] = {}
        self.poses: list[tuple[float, list[float]]] = []
        self.status: dict[str, list[ResetStatus]] = {}
        self.subs = [
            session.declare_subscriber(keys.encoders_js, self._js),
            session.declare_subscriber(keys.arm_cp, self._cp),
            session.declare_subscriber(keys.reset_status, self._st),
            session.declare_subscriber(keys.operating_state, self._op),
        ]
        time.sleep(0.3)

    def _js(self, s) -> None:
        m = decode(s.payload.to_bytes(), EncodersMeasuredJs, mime_of(s.encoding))
        with self.lock:
            self.samples.append((time.monotonic(), m.q, m.theta2c, m.seq))
            self.last_sample_wall = time.time()

    def _op(self, s) -> None:
        st = decode(s.payload.to_bytes(), OperatingState, mime_of(s.encoding))
        with self.lock:
            self.state = st
            if st.move_id is not None and st.tube_radius is not None:
                self.tube_radius[st.move_id] = st.tube_radius  # the tube certified around that move
                self.tube_from[st.move_id] = st.tube_from or 0.0  # and where it begins

    def _cp(self, s) -> None:
        m = decode(s.payload.to_bytes(), ArmMeasuredCp, mime_of(s.encoding))
        with self.lock:
            self.poses.append((time.monotonic(), m.zxz))

    def _st(self, s) -> None:
        st = decode(s.payload.to_bytes(), ResetStatus, mime_of(s.encoding))
        with self.lock:
            self.status.setdefault(st.request_id, []).append(st)

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()

    def wait(self, rid: str, phases=("done", "failed", "aborted"), timeout: float = 200) -> ResetStatus:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            with self.lock:
                for st in self.status.get(rid, []):
                    if st.phase in phases:
                        return st
            time.sleep(0.02)
        raise TimeoutError(f"reset {rid}: no {phases}")


def reset(session, keys, target=None, strategy="paper", timeout: float = 200, metric="time"):
    """One reset through the client; (final status, monotonic time of the request, motion
    seconds from the `moving` status to the `done` one or None)."""
    outcome = client.reset_and_wait(session, keys, target, strategy, timeout, metric=metric)
    if outcome.final is None or outcome.final.phase not in client.TERMINAL:
        raise TimeoutError(f"reset {outcome.request_id}: no outcome in {timeout} s")
    moving = [s.stamp for s in outcome.statuses if s.phase == "moving"]
    motion = outcome.final.stamp - moving[0] if moving and outcome.final.phase == "done" else None
    return outcome.final, outcome.put_at, motion
