"""The container deployment, against running containers: a reset from the host, a planner
replica killed mid-reset, the orchestrator killed mid-move, the encoder container paused
mid-move, the router restarted, the motor container cut off the Zenoh network; and bad
configuration. Each fault test measures its figure and leaves the stack healthy.

Needs a Docker engine (skipped with the reason otherwise). The image is built by
docker/build.sh, cached by a hash of the project's files.
"""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import zenoh

from schemas.messages import EncodersMeasuredJs, OperatingState, decode, mime_of
from services import client
from services.config import load_config, with_endpoint
from services.keys import Keys
from services.runtime import zenoh_config
from tests.conftest import REPO, TABLE1_DEG

SERVICES = ("encoder", "motor", "planner", "orchestrator", "recorder")
COMPOSE = REPO / "docker" / "compose.yaml"
LAB = REPO / "docker" / "compose.lab.yaml"
HARDWARE = REPO / "docker" / "compose.hardware.yaml"


def _docker_reason() -> str | None:
    if shutil.which("docker") is None or shutil.which("docker-compose") is None:
        return "no docker / docker-compose on this machine"
    try:
        ok = subprocess.run(["docker", "info"], capture_output=True, timeout=30).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        ok = False
    return None if ok else "the Docker engine does not answer (docker info)"


REASON = _docker_reason()
pytestmark = [pytest.mark.skipif(REASON is not None, reason=REASON or ""), pytest.mark.timeout(900)]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Stack:
    """One compose project of the deployment, its router published on a free host port."""

    def __init__(self, image: str, project: str, port: int, certs: Path) -> None:
        self.image, self.project, self.port, self.certs = image, project, port, certs
        self.env = {
            "QSPM_IMAGE": image,
            "QSPM_ROUTER_PORT": str(port),
            "QSPM_CERTS_DIR": str(certs),
            "PATH": "/usr/local/bin:/usr/bin:/bin",
        }
        self.keys = Keys("qspm1")
        self.session = None

    def compose(
        self, *args: str, timeout: float = 180, check: bool = True, files=(COMPOSE,), env: dict | None = None
    ) -> subprocess.CompletedProcess:
        flags = [x for f in files for x in ("-f", str(f))]
        proc = subprocess.run(
            ["docker-compose", "-p", self.project, *flags, *args],
            env={**self.env, **(env or {})},
            capture_output=True,
            text=True,
            timeout=timeout,
        )
        if check and proc.returncode != 0:
            raise AssertionError(f"docker-compose {' '.join(args)}: {proc.stderr[-2000:]}")
        return proc

    def container(self, service: str, index: int = 1) -> str:
        return f"{self.project}_{service}_{index}"

    def docker(self, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
        return subprocess.run(["docker", *args], capture_output=True, text=True, timeout=timeout)

    def logs(self, service: str, index: int = 1) -> list[dict]:
        out = self.docker("logs", self.container(service, index)).stderr
        events = []
        for line in out.splitlines():
            try:
                events.append(json.loads(line))
            except ValueError:
                pass
        return events

    def client_config(self, port: int | None = None):
        """The host's client: mutual TLS as the lab's operator."""
        cfg = with_endpoint(load_config(), f"tls/127.0.0.1:{port or self.port}")
        return replace(cfg, security=replace(cfg.security, certs=str(self.certs), principal="operator-local"))

    def connect(self, port: int | None = None) -> None:
        self.session = client.open_session(self.client_config(port), wait_s=30)

    def ready(self, timeout: float = 60) -> set[str]:
        return client.wait_ready(self.session, self.keys, SERVICES, timeout)

    def reset(self, **kw) -> client.ResetOutcome:
        return client.reset_and_wait(self.session, self.keys, timeout=kw.pop("timeout", 60), **kw)

    def away(self) -> None:
        """Move to Table 1 trial 1, so that the next reset has a 4 s move to make. A move
        the motor service stopped for a gap in the encoder feed over its watchdog (it happens
        on this 2-core machine with eight containers and a test run beside them: the
        watchdog doing its job) is made again once: this is the next test's set-up."""
        for attempt in range(2):
            out = self.reset(target=np.radians(TABLE1_DEG[0]).tolist(), strategy="synchronized")
            stale = out.final is not None and out.final.error is not None and out.final.error.code == "STALE_STATE"
            if not stale:
                break
            print(f"set-up move stopped by the encoder watchdog (attempt {attempt + 1})")
        assert out.final is not None and out.final.phase == "done", (out.phases, out.final and out.final.error)
        time.sleep(0.3)


class Watch:
    """Host-side record of the encoder stream and the motor state, with host times."""

    def __init__(self, stack: Stack) -> None:
        self.samples: list[tuple[float, np.ndarray]] = []
        self.states: list[tuple[float, OperatingState]] = []
        self.lock = threading.Lock()
        s, k = stack.session, stack.keys
        self.subs = [s.declare_subscriber(k.encoders_js, self._enc), s.declare_subscriber(k.operating_state, self._st)]

    def _enc(self, sample) -> None:
        msg = decode(sample.payload.to_bytes(), EncodersMeasuredJs, mime_of(sample.encoding))
        with self.lock:
            self.samples.append((time.time(), np.asarray(msg.q)))

    def _st(self, sample) -> None:
        msg = decode(sample.payload.to_bytes(), OperatingState, mime_of(sample.encoding))
        with self.lock:
            self.states.append((time.time(), msg))

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def _reset_in_background(stack: Stack, **kw):
    box: dict = {}
    t = threading.Thread(target=lambda: box.setdefault("out", stack.reset(**kw)), daemon=True)
    t.start()
    return t, box


def _wait_moving(stack: Stack, watch: Watch, timeout: float = 10) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        with watch.lock:
            if watch.states and watch.states[-1][1].is_busy:
                return
        time.sleep(0.02)
    raise AssertionError("the reset did not start moving")


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    from services import certs
    from tests.system import docker_image

    lab = tmp_path_factory.mktemp("certs")
    certs.init(lab, ["local"], ["local"], ["localhost", "127.0.0.1", "router"])
    st = Stack(docker_image.image(), f"qspmtest{int(time.time()) % 100000}", _free_port(), lab)
    try:
        t0 = time.monotonic()
        st.compose("up", "-d")
        st.connect()
        up = st.ready(90)
        st.start_to_ready_s = time.monotonic() - t0
        assert set(SERVICES) <= up, up
        yield st
    finally:
        if st.session is not None:
            st.session.close()
        st.compose("down", "-v", "-t", "5", check=False, timeout=120, files=(COMPOSE, LAB))


def test_a_reset_from_the_host_against_the_containers(stack):
    print(f"start-to-ready {stack.start_to_ready_s:.1f} s")
    assert stack.start_to_ready_s < 60
    out = stack.reset()
    assert out.final.phase == "done", (out.phases, out.final.error, stack.logs("planner")[-8:])
    # TLS only: a plain client of the published port gets nowhere; the router says how it listens.
    with pytest.raises(zenoh.ZError):
        zenoh.open(zenoh_config(with_endpoint(load_config(), f"tcp/127.0.0.1:{stack.port}")))
    ready = [e for e in stack.logs("router") if e.get("event") == "ready"]
    assert ready and ready[-1]["tls"] and ready[-1]["listen"] == ["tls/0.0.0.0:7447"], ready


def test_planner_replica_killed_mid_reset(stack):
    stack.compose("up", "-d", "--scale", "planner=2", "--no-recreate")
    stack.ready()
    stack.away()
    watch = Watch(stack)
    try:
        t, box = _reset_in_background(stack)
        _wait_moving(stack, watch)
        assert stack.docker("kill", stack.container("planner", 2)).returncode == 0
        t.join(60)
        out = box["out"]
        assert out.final is not None and out.final.phase in ("done", "failed"), out.phases
        assert out.final.phase == "done", out.final  # the plan was made: the move does not need the planner
    finally:
        watch.close()
    # The restarted replica serves again and the next reset succeeds.
    assert stack.docker("start", stack.container("planner", 2)).returncode == 0
    stack.ready()
    stack.away()  # a reset that moves (away() asserts it is done), planned by either replica
    stack.compose("up", "-d", "--scale", "planner=1", "--no-recreate")


def test_orchestrator_killed_mid_move_the_motor_service_finishes_the_certified_move(stack):
    stack.away()
    watch = Watch(stack)
    try:
        t, _ = _reset_in_background(stack, timeout=15)
        _wait_moving(stack, watch)
        killed_at = time.time()
        assert stack.docker("kill", stack.container("orchestrator")).returncode == 0
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline:
            with watch.lock:
                last = watch.states[-1][1] if watch.states else None
            if last is not None and not last.is_busy and watch.states[-1][0] > killed_at:
                break
            time.sleep(0.05)
        assert last is not None and not last.is_busy and last.state == "ENABLED", last
        with watch.lock:
            q = watch.samples[-1][1]
        assert np.degrees(np.abs(q - np.radians([-45.0, 11.9, -101.9]))).max() < 0.6  # Q_C: the move finished
        events = [e for e in stack.logs("motor") if e.get("event") == "orchestrator_lost"]
        assert events, "the motor service did not report the orchestrator's loss"
        t.join(20)
    finally:  # whatever is asserted here, the next tests get their orchestrator back
        watch.close()
        assert stack.docker("start", stack.container("orchestrator")).returncode == 0
    stack.ready()
    stack.away()  # the restarted orchestrator runs a reset that moves (away() asserts it is done)


def test_encoder_paused_mid_move_stops_the_drives_within_150_ms_of_the_last_sample(stack):
    stack.away()
    watch = Watch(stack)
    encoder = stack.container("encoder")
    try:
        before = len([e for e in stack.logs("motor") if e.get("event") == "quick_stop"])
        t, box = _reset_in_background(stack)
        _wait_moving(stack, watch)
        time.sleep(0.5)
        assert stack.docker("pause", encoder).returncode == 0
        try:
            time.sleep(1.0)
            with watch.lock:
                last_sample = watch.samples[-1][0]
            stops = [e for e in stack.logs("motor") if e.get("event") == "quick_stop"][before:]
        finally:  # whatever is asserted here, the next tests get their encoder back
            assert stack.docker("unpause", encoder).returncode == 0
        assert stops and stops[0]["cause"] == "STALE_STATE", f"the motor service did not stop: {stops}"
        # When every drive read the broadcast back, else when the last one was told.
        delay_ms = ((stops[0].get("broadcast_ts") or stops[0]["ts"]) - last_sample) * 1e3
        print(f"quick stop {delay_ms:.0f} ms after the last encoder sample the host saw ({stops[0].get('path')})")
        assert delay_ms < 150
        t.join(30)
        assert box["out"].final.phase in ("failed", "aborted")
        time.sleep(1.0)
        with watch.lock:  # stopped short of Q_C and at rest
            q1 = watch.samples[-1][1]
        time.sleep(0.5)
        with watch.lock:
            q2 = watch.samples[-1][1]
        assert np.abs(q2 - q1).max() < np.radians(0.05)
        assert np.degrees(np.abs(q2 - np.radians([-45.0, 11.9, -101.9]))).max() > 1.0
    finally:
        watch.close()
    out = stack.reset()
    assert out.final.phase == "done", (
        out.phases,
        out.final.error,
        stack.logs("planner")[-8:],
    )  # recovers from where it stopped


def test_router_restart_every_service_reconnects_by_itself(stack):
    t0 = time.monotonic()
    assert stack.docker("restart", "-t", "2", stack.container("router")).returncode == 0
    stack.session.close()
    stack.connect()
    up = stack.ready(30)
    took = time.monotonic() - t0
    print(f"all services back {took:.1f} s after the router restart began")
    assert set(SERVICES) <= up and took < 15
    stack.away()  # a reset that moves, through the restarted router (away() asserts it is done)


def test_motor_cut_off_the_fabric_mid_move_quick_stops(stack):
    stack.away()
    watch = Watch(stack)
    network = f"{stack.project}_fabric"
    try:
        t, box = _reset_in_background(stack, timeout=20)
        _wait_moving(stack, watch)
        time.sleep(0.5)
        assert stack.docker("network", "disconnect", network, stack.container("motor")).returncode == 0
        time.sleep(1.5)
        with watch.lock:
            q1 = watch.samples[-1][1]
        time.sleep(0.5)
        with watch.lock:
            q2 = watch.samples[-1][1]
        assert np.abs(q2 - q1).max() < np.radians(0.05), "the drives kept moving"
        assert np.degrees(np.abs(q2 - np.radians([-45.0, 11.9, -101.9]))).max() > 1.0
    finally:
        watch.close()
        stack.docker("network", "connect", network, stack.container("motor"))
    t.join(30)
    stack.ready(30)
    out = stack.reset()
    assert out.final.phase == "done", (out.phases, out.final.error, stack.logs("planner")[-8:])


def test_bad_router_config_is_one_line_naming_the_file(stack, tmp_path: Path):
    bad = tmp_path / "zenohd.json5"
    bad.write_text('{ mode: "router", listen: { endpoints: ["tcp/0.0.0.0:7447"] ')
    proc = stack.docker(
        "run",
        "--rm",
        "-v",
        f"{bad}:/etc/qspm/zenohd.json5:ro",
        stack.image,
        "qspm-router",
        "-c",
        "/etc/qspm/zenohd.json5",
    )
    assert proc.returncode == 2
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "/etc/qspm/zenohd.json5" in lines[0] and "line:column" in lines[0], lines


def test_router_port_in_use_fails_and_nothing_starts(stack):
    busy = Stack(stack.image, stack.project + "b", stack.port, stack.certs)  # the running stack holds the port
    try:
        proc = busy.compose("up", "-d", check=False)
        said = proc.stderr + proc.stdout
        assert proc.returncode != 0 and str(stack.port) in said and "allocated" in said, said[-1500:]
    finally:
        busy.compose("down", "-v", "-t", "2", check=False)


def test_a_client_of_the_lab_router_only_plans_and_resets(stack):
    """Two routers on two networks: the lab router peers with the device's; a client that
    knows only the lab router's port sees the services, plans and resets."""
    lab_port = _free_port()
    env = {"QSPM_LAB_ROUTER_PORT": str(lab_port)}
    stack.compose("up", "-d", "--no-recreate", "lab-router", files=(COMPOSE, LAB), env=env)
    remote = Stack(stack.image, stack.project, stack.port, stack.certs)
    try:
        remote.connect(lab_port)
        assert set(SERVICES) <= remote.ready(30)
        pool = client.PlannerPool(remote.session, remote.keys)
        try:
            from schemas.messages import PlanReply, PlanRequestMsg

            # Right after the lab router starts, queries through it time out for a few
            # seconds while liveliness already passes (the routers' query routes settle).
            t0 = time.monotonic()
            req = PlanRequestMsg(q0=np.radians(TABLE1_DEG[2]).tolist(), metric="time")
            for _ in range(10):
                got = pool.plan(req, timeout=2.0)
                if isinstance(got, PlanReply):
                    break
            print(f"first plan through the lab router {time.monotonic() - t0:.1f} s after it was up")
            assert isinstance(got, PlanReply) and got.morphology == "timefield", got
        finally:
            pool.close()
        out = remote.reset()
        assert out.final.phase == "done", (out.phases, out.final.error, stack.logs("planner")[-8:])
    finally:
        if remote.session is not None:
            remote.session.close()
        stack.compose("rm", "-s", "-f", "lab-router", files=(COMPOSE, LAB), check=False)


def test_hardware_override_with_a_missing_device_names_it_and_starts_nothing(stack, tmp_path: Path):
    hw = Stack(stack.image, stack.project + "hw", _free_port(), stack.certs)
    env = {
        "QSPM_ENCODER_TTY": "/dev/qspm-no-such-tty",
        "QSPM_DEVICE_FILE": str(REPO / "drivers" / "data" / "device_sim.toml"),
    }
    try:
        proc = hw.compose("up", "-d", "--no-deps", "encoder", files=(COMPOSE, HARDWARE), env=env, check=False)
        said = proc.stderr + proc.stdout
        assert proc.returncode != 0 and "/dev/qspm-no-such-tty" in said, said[-1500:]
    finally:
        hw.compose("down", "-v", "-t", "2", files=(COMPOSE, HARDWARE), env=env, check=False)


def test_the_viz_profile_serves_foxglove_on_the_hosts_loopback(stack):
    """`--profile viz`: the viz container (an observer's certificate) serves Foxglove on the
    host's loopback, with the scene's channels and the readings mirrored at their rate."""
    from websockets.exceptions import WebSocketException

    from qspm.bench.foxglove_client import Foxglove

    port = _free_port()
    env = {"QSPM_VIZ_PORT": str(port)}
    stack.compose("--profile", "viz", "up", "-d", "--no-recreate", "viz", env=env)
    try:
        t0, fox = time.monotonic(), None
        while fox is None and time.monotonic() - t0 < 60:
            try:
                fox = Foxglove(f"ws://127.0.0.1:{port}")
            except (OSError, WebSocketException):  # still starting: its port refuses, or closes at once
                time.sleep(0.5)
        assert fox is not None, stack.docker("logs", stack.container("viz")).stderr[-2000:]
        try:
            fox.pump(2.0)
            topics = {c["topic"] for c in fox.channels.values()}
            assert {"/scene/mechanism", "/scene/frames", "/joint_space/boundary", stack.keys.encoders_js} <= topics
            fox.subscribe_all()
            fox.pump(2.0)
            assert len(fox.got.get(stack.keys.encoders_js, [])) >= 100 and fox.got.get("/scene/frames")
        finally:
            fox.close()
    finally:
        stack.compose("--profile", "viz", "rm", "-s", "-f", "viz", env=env, check=False)
