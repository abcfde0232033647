"""The product end to end: router, simulated device and services as real processes on
127.0.0.1, driven through Zenoh exactly as users and remote clients drive it."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from drivers.config import load_device
from qspm.harness import Running
from schemas.messages import (
    JSON,
    MSGPACK,
    ErrorReply,
    Estop,
    MoveJp,
    OperatingState,
    PlanReply,
    ResetRequest,
    ResetStatus,
    StateCommand,
    decode,
    encode,
    mime_of,
)
from schemas.names import MORPHOLOGIES
from services import client
from services.config import load_config, with_endpoint
from services.keys import Keys
from services.log import read_events
from services.reset_machine import ESTOP_HOLDOFF_S
from services.runtime import zenoh_config
from tests.conftest import KNOWN_COLLIDING_DEG, Q_C_DEG, REPO, TABLE1_DEG, TEST_CACHE

PORT = 17461
ENDPOINT = f"tcp/127.0.0.1:{PORT}"
KEYS = Keys("qspm1")
pytestmark = pytest.mark.timeout(400)


@pytest.fixture(scope="module")
def stack():
    """The whole stack on the simulated device, ready by its liveliness tokens."""
    running = Running(PORT, start_deg=list(TABLE1_DEG[0]))
    with running:
        yield running


@pytest.fixture()
def session(stack):
    s = zenoh.open(zenoh_config(with_endpoint(load_config(), ENDPOINT)))
    try:
        yield s
    finally:
        s.close()


class Watch:
    """Latest operating state and joint readings, and every reset status."""

    def __init__(self, session):
        self.lock = threading.Lock()
        self.op: OperatingState | None = None
        self.q: np.ndarray | None = None
        self.statuses: list[ResetStatus] = []
        self.phases: dict[str, list[str]] = {}  # per reset run through the client
        self.subs = [
            session.declare_subscriber(KEYS.operating_state, self._op),
            session.declare_subscriber(KEYS.encoders_js, self._q),
            session.declare_subscriber(KEYS.reset_status, self._st),
        ]
        time.sleep(0.4)

    def _op(self, s):
        with self.lock:
            self.op = decode(s.payload.to_bytes(), OperatingState, mime_of(s.encoding))

    def _q(self, s):
        with self.lock:
            self.q = np.asarray(msgpack.unpackb(s.payload.to_bytes())["q"])

    def _st(self, s):
        with self.lock:
            self.statuses.append(decode(s.payload.to_bytes(), ResetStatus, mime_of(s.encoding)))

    def close(self):
        for sub in self.subs:
            sub.undeclare()

    def wait_status(self, rid, phases=("done", "failed", "aborted"), timeout=60.0):
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            with self.lock:
                for st in self.statuses:
                    if st.request_id == rid and st.phase in phases:
                        return st
            time.sleep(0.05)
        raise AssertionError(f"no {phases} status for {rid}")


def reset(session, watch, rid, target=None, strategy="paper", timeout=90.0):
    """One reset through the client every tool uses; the final status."""
    target = None if target is None else list(target)
    out = client.reset_and_wait(session, KEYS, target, strategy, timeout=timeout, request_id=rid)
    assert out.final is not None, f"no status for {rid}"
    watch.phases[rid] = out.phases  # as the client heard them
    return out.final


def _estopped_reset(session, w, rid, target, strategy, rng, checker, aspect) -> None:
    """A reset e-stopped at a random instant of its motion: it ends aborted (the orchestrator
    saw the e-stop first) or failed (the motors' FAULT reached it first), or done if the move
    ended first; the device is left at a valid state in A3."""
    session.put(
        KEYS.reset, encode(ResetRequest(request_id=rid, target=list(target), strategy=strategy)), encoding=MSGPACK
    )
    moving = w.wait_status(rid, phases=("moving",), timeout=20)
    travel = np.abs(np.diff(np.asarray(moving.path), axis=0)).max(axis=1).sum()
    time.sleep(rng.uniform(0.05, 0.8) * travel / load_device().motors.joint_speed_max)
    session.put(KEYS.estop, encode(Estop(reason=f"test {rid}")), encoding=MSGPACK)
    end = w.wait_status(rid, timeout=20)
    assert end.phase in ("aborted", "failed", "done"), end
    time.sleep(ESTOP_HOLDOFF_S + 0.1)  # the quick stop, a fresh reading, the orchestrator's e-stop hold-off
    with w.lock:
        q = w.q.copy()
    rep = checker.check(q, seed=aspect.seeds(q[None])[0][0])
    assert rep.valid and aspect.touches(q[None])[0], (rid, strategy, np.degrees(q).round(3), rep.reasons)


def test_table1_resets_end_at_q_c_and_estops_anywhere_are_recoverable(session, checker, aspect):
    """Every Table 1 point: a PTP reset brings the device there, and the Table 1 reset from
    there (strategies alternating) ends at Q_C, through planning, moving, done. On the way to
    the next point, two e-stops at random instants (both strategies, 8 in all): each leaves
    the device at a valid state in A3, and the next reset from there is accepted, planned,
    certified and moving; the one after the second runs to the point. (Two tests once, with
    their own moves: 132 s of the suite; sharing the moves takes about two thirds of that.)"""
    rng = np.random.default_rng(20)
    w = Watch(session)
    stops = 0
    try:
        for k, point in enumerate(TABLE1_DEG):
            st = reset(session, w, f"to-{k}", target=np.radians(point), strategy="synchronized")
            assert st.phase == "done", (k, st.error)
            st = reset(session, w, f"home-{k}", strategy="paper" if k % 2 == 0 else "synchronized")
            assert st.phase == "done", (k, st.error)
            assert w.phases[f"home-{k}"] == ["planning", "moving", "done"]
            assert np.max(np.abs(np.degrees(st.final_error))) <= 0.5
            time.sleep(0.3)
            with w.lock:
                assert np.allclose(np.degrees(w.q), Q_C_DEG, atol=0.5)
            following = np.radians(TABLE1_DEG[(k + 1) % len(TABLE1_DEG)])
            for n in range(2):
                strategy = ("paper", "synchronized")[(k + n) % 2]
                _estopped_reset(session, w, f"es-{k}-{n}", following, strategy, rng, checker, aspect)
                stops += 1
        st = reset(session, w, "es-home")
        assert st.phase == "done", st.error
        assert stops == 8
    finally:
        w.close()


def test_second_reset_while_one_runs_is_busy(session):
    w = Watch(session)
    try:
        session.put(
            KEYS.reset,
            encode(ResetRequest(request_id="busy-a", target=np.radians(TABLE1_DEG[1]).tolist())),
            encoding=MSGPACK,
        )
        w.wait_status("busy-a", phases=("moving",), timeout=20)
        session.put(KEYS.reset, encode(ResetRequest(request_id="busy-b")), encoding=MSGPACK)
        st = w.wait_status("busy-b", timeout=10)
        assert st.phase == "failed" and st.error.code == "BUSY"
        st = w.wait_status("busy-a")
        assert st.phase == "done", st.error
    finally:
        w.close()


def test_plan_query_msgpack_and_json_clients(session):
    # A plain msgpack-library client, not our schemas.
    q0 = np.radians(TABLE1_DEG[2]).tolist()
    payload = msgpack.packb({"v": 1, "q0": q0, "planner": "auto"})
    replies = list(session.get(KEYS.plan, payload=payload, encoding=MSGPACK, timeout=10))
    # One reply and the get's end: no "Timeout" error from a planner that never ended the query.
    assert [r.err.payload.to_bytes() for r in replies if r.ok is None] == []
    [r] = replies
    assert mime_of(r.ok.encoding) == MSGPACK
    rep = msgpack.unpackb(r.ok.payload.to_bytes())
    assert (
        rep["ok"] is True
        and np.allclose(rep["waypoints"][0], q0)
        and np.allclose(rep["waypoints"][-1], np.radians(Q_C_DEG))
    )
    # JSON in, JSON out.
    body = json.dumps({"q0": q0, "qf": None}).encode()
    [r] = [
        r for r in session.get(KEYS.plan, payload=body, encoding=zenoh.Encoding.APPLICATION_JSON, timeout=10) if r.ok
    ]
    assert mime_of(r.ok.encoding) == JSON
    rep = json.loads(r.ok.payload.to_bytes())
    assert rep["ok"] is True and rep["certificate"]["min_clearance_mm"] >= 2.0
    # Trial 3 needs a sampling planner; auto gives RRT-Connect a time budget, so on a loaded
    # machine the grid geodesic behind it may answer instead: any named morphology is right.
    assert decode(r.ok.payload.to_bytes(), PlanReply, JSON).morphology in MORPHOLOGIES
    # Outside A3: a structured error in the request's encoding.
    bad = json.dumps({"q0": np.radians(KNOWN_COLLIDING_DEG).tolist()}).encode()
    [r] = [r for r in session.get(KEYS.plan, payload=bad, encoding=zenoh.Encoding.APPLICATION_JSON, timeout=10) if r.ok]
    err = decode(r.ok.payload.to_bytes(), ErrorReply, JSON)
    assert err.error.code == "START_OUTSIDE_ASPECT"


def _zenoh_cli_argv(*args: str) -> list[str]:
    """The real zenoh-cli (PyPI, a test dependency), as a client of the stack's router."""
    import shutil
    import sys

    exe = shutil.which("zenoh", path=os.path.dirname(sys.executable))
    assert exe, "zenoh-cli is a test dependency"
    return [exe, "--mode", "client", "--connect", ENDPOINT, "--cfg", "scouting/multicast/enabled:false", *args]


def _zenoh_cli(*args: str, timeout: float = 30) -> subprocess.CompletedProcess:
    return subprocess.run(_zenoh_cli_argv(*args), capture_output=True, text=True, timeout=timeout)


def test_generic_json_clients_without_an_encoding_header(session):
    """zenoh-cli sends JSON with no encoding header: a plan query is answered in JSON, a reset
    put runs a reset, and its status can be followed with our codec plugin (msgpack)."""
    q0 = np.radians(TABLE1_DEG[1]).tolist()
    got = _zenoh_cli("get", "-s", KEYS.plan, "-v", json.dumps({"q0": q0}), "--decoder", "json")
    assert got.returncode == 0, got.stderr
    rep = json.loads(got.stdout.strip().splitlines()[-1])
    assert rep["ok"] is True and np.allclose(rep["waypoints"][0], q0)
    watch = Watch(session)
    statuses = subprocess.Popen(
        _zenoh_cli_argv("subscribe", "-k", KEYS.reset_status, "--decoder", "msgpack"), stdout=subprocess.PIPE, text=True
    )
    try:
        time.sleep(1.0)
        target = np.radians(TABLE1_DEG[0]).tolist()
        put = _zenoh_cli("put", "-k", KEYS.reset, "-v", json.dumps({"request_id": "zenoh-cli-1", "target": target}))
        assert put.returncode == 0, put.stderr
        st = watch.wait_status("zenoh-cli-1", timeout=60)
        assert st.phase == "done", st
    finally:
        watch.close()
        statuses.terminate()
        out, _ = statuses.communicate(timeout=10)
    shown = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    assert any(m.get("request_id") == "zenoh-cli-1" and m.get("phase") == "done" for m in shown), out[-800:]


def _still(w, seconds=1.0):
    with w.lock:
        q0 = None if w.q is None else w.q.copy()
    time.sleep(seconds)
    with w.lock:
        return q0 is not None and np.allclose(w.q, q0, atol=math.radians(0.1))


def test_malformed_payloads_get_errors_and_no_motion(session):
    w = Watch(session)
    try:
        garbage = [b"\xc1\xc1", msgpack.packb({"v": 1, "command": "fly"}), msgpack.packb([1, 2, 3]), b"{not json"]
        for key in (KEYS.state_command, KEYS.move_jp, KEYS.servo_jf):
            for g in garbage:
                session.put(key, g, encoding=MSGPACK)
            time.sleep(0.3)
            with w.lock:
                assert w.op.last_error is not None and w.op.last_error.code == "INVALID_REQUEST", key
        # A well-formed but uncertified path (through a collision) is refused too; the motors
        # are enabled first, so the refusal is the certifier's and not the state's.
        session.put(KEYS.state_command, encode(StateCommand(command="enable")), encoding=MSGPACK)
        time.sleep(0.4)
        with w.lock:
            q = w.q.tolist()
            assert w.op.state == "ENABLED"
        session.put(
            KEYS.move_jp,
            encode(MoveJp(move_id="bad", waypoints=[q, np.radians(KNOWN_COLLIDING_DEG).tolist()])),
            encoding=MSGPACK,
        )
        deadline = time.monotonic() + 5  # the motor service predicts and certifies both strategies first
        while time.monotonic() < deadline:
            with w.lock:
                if w.op.last_error is not None:
                    break
            time.sleep(0.02)
        with w.lock:
            assert w.op.last_error is not None and w.op.last_error.code == "PATH_NOT_CERTIFIED", w.op
            assert not w.op.is_busy
        session.put(KEYS.reset, b"\x93\x01", encoding=MSGPACK)
        st = w.wait_status("invalid", timeout=5)
        assert st.phase == "failed" and st.error.code == "INVALID_REQUEST"
        # A refused payload that carries a well-formed request_id is answered under that id.
        session.put(KEYS.reset, json.dumps({"request_id": "mine-1", "strategy": "bogus"}).encode(), encoding=JSON)
        st = w.wait_status("mine-1", timeout=5)
        assert st.phase == "failed" and st.error.code == "INVALID_REQUEST" and "strategy" in st.error.message
        [r] = [r for r in session.get(KEYS.plan, payload=b"\xff\xfe", encoding=MSGPACK, timeout=10) if r.ok]
        assert decode(r.ok.payload.to_bytes(), ErrorReply).error.code == "INVALID_REQUEST"
        assert _still(w)
    finally:
        w.close()


def test_estop_stops_a_reset(session):
    # synchronized: the motion stays on the certified segment, so wherever the e-stop halts
    # it the device is inside A3 and a new reset can start (paper execution can leave it).
    w = Watch(session)
    try:
        session.put(
            KEYS.reset,
            encode(
                ResetRequest(request_id="estop-a", target=np.radians(TABLE1_DEG[3]).tolist(), strategy="synchronized")
            ),
            encoding=MSGPACK,
        )
        w.wait_status("estop-a", phases=("moving",), timeout=20)
        time.sleep(0.5)
        session.put(KEYS.estop, b"", encoding=MSGPACK)  # even a malformed e-stop is honoured
        st = w.wait_status("estop-a", timeout=10)
        # Two services see the e-stop: the orchestrator (aborted) and the motor service, whose
        # FAULT may reach the orchestrator first (failed). Either way the cause is the e-stop.
        assert st.phase in ("aborted", "failed") and st.error.code == "ESTOP", st
        time.sleep(0.5)
        with w.lock:
            assert w.op.state == "FAULT" and not w.op.is_busy
        assert _still(w, 0.8)
        assert reset(session, w, "after-estop").phase == "done"  # a reset re-enables and recovers
    finally:
        w.close()


def test_stale_encoder_stream_stops_the_motors(session, stack):
    """Freeze the encoder service mid-move: the motor service must stop the drives once the
    reading is stale (its watchdog thread, or a control cycle that ticks first), and the
    controller must fault."""
    motor_log = Path(stack.info["logs"]) / "motor.log"
    w = Watch(session)
    try:
        session.put(
            KEYS.reset,
            encode(
                ResetRequest(request_id="stale-a", target=np.radians(TABLE1_DEG[1]).tolist(), strategy="synchronized")
            ),
            encoding=MSGPACK,
        )
        w.wait_status("stale-a", phases=("moving",), timeout=20)
        time.sleep(0.5)
        pid = stack.info["pids"]["encoder"]
        before = len(read_events(motor_log, "quick_stop"))
        os.kill(pid, signal.SIGSTOP)
        try:
            st = w.wait_status("stale-a", timeout=10)
            assert st.phase == "failed" and st.error.code == "STALE_STATE"
            time.sleep(0.3)
            with w.lock:
                assert w.op.state == "FAULT" and w.op.last_error.code == "STALE_STATE"
            stops = read_events(motor_log, "quick_stop")[before:]
            # The watchdog thread wakes 1 ms after the reading goes stale; a control cycle that
            # ticks in between stops first (both are the same quick stop, logged by path).
            assert stops and stops[0]["cause"] == "STALE_STATE", stops
            assert stops[0]["path"] in ("watchdog", "control cycle"), stops[0]
            if stops[0]["path"] == "watchdog":
                assert stops[0]["reading_age_ms"] >= load_config().watchdog_s * 1e3, stops[
                    0
                ]  # never before it is stale
        finally:
            os.kill(pid, signal.SIGCONT)
        st = reset(session, w, "stale-home")
        assert st.phase == "done", st.error
        # The freeze is in the motor service's log as a gap in the readings it got, with how
        # long the first reading after it took to arrive (short if the encoder stamped it after
        # the freeze, about the gap if it was frozen between stamping and publishing: both seen).
        gaps = [e for e in read_events(motor_log, "encoder_gap") if e["gap_ms"] >= load_config().watchdog_s * 1e3]
        assert gaps and gaps[-1]["transit_ms"] >= 0, gaps
    finally:
        w.close()


def test_reset_to_where_the_device_is_completes(session):
    """A zero-length PTP move finishes within one control cycle: still a clean `done`."""
    w = Watch(session)
    try:
        time.sleep(0.3)
        with w.lock:
            here = w.q.tolist()
        st = reset(session, w, "stay", target=here)
        assert st.phase == "done", st.error
        assert np.max(np.abs(np.degrees(st.final_error))) <= 0.5
    finally:
        w.close()


def _recorder(mcap_file) -> subprocess.Popen:
    """A recorder process of its own on this module's stack, returned once it said `ready`
    (its subscriber is declared right after its token: half a second later it records)."""
    import sys

    env = dict(os.environ, QSPM_CONNECT=ENDPOINT)
    rec = subprocess.Popen(
        [sys.executable, "-m", "services.recorder", "--out", str(mcap_file)], env=env, stderr=subprocess.PIPE, text=True
    )
    events: list[str] = []
    while "ready" not in events:
        line = rec.stderr.readline()
        if not line:
            rec.kill()
            raise AssertionError(f"the recorder ended: {events}")
        events += [json.loads(line)["event"]] if line.startswith("{") else []
    time.sleep(0.5)
    return rec


def test_recorder_writes_every_key_to_mcap(session, tmp_path):
    """A recorder process of its own beside the stack's (`qspm up --record` starts the same
    one): across a reset, its MCAP gets every key, opens, and converts to CSV per key."""
    from qspm.recordings import plot, to_csv

    mcap_file = tmp_path / "session.mcap"
    rec = _recorder(mcap_file)
    w = Watch(session)
    try:
        with w.lock:
            here = np.degrees(w.q)
        # The nearest Table 1 point at least 10 deg away: a short reset that moves.
        target = min((p for p in TABLE1_DEG if np.abs(p - here).max() >= 10), key=lambda p: np.abs(p - here).max())
        st = reset(session, w, "recorded", target=np.radians(target))
        assert st.phase == "done", st.error
        session.put(KEYS.reset, b"\xc1", encoding=MSGPACK)  # never MessagePack: refused, and kept apart
        time.sleep(0.5)
    finally:
        w.close()
        rec.send_signal(signal.SIGINT)
        rec.communicate(timeout=20)
    assert rec.returncode == 0
    files = {p.name for p in to_csv(mcap_file, tmp_path / "csv")}
    for key in (
        KEYS.encoders_js,
        KEYS.arm_cp,
        KEYS.motors_js,
        KEYS.operating_state,
        KEYS.reset,
        KEYS.reset_status,
        KEYS.move_jp,
    ):
        assert key.replace("/", "__") + ".csv" in files, key
    rows = (tmp_path / "csv" / (KEYS.encoders_js.replace("/", "__") + ".csv")).read_text().splitlines()
    assert rows[0].startswith("log_time_s") and "q_0" in rows[0] and len(rows) > 100
    png = plot(mcap_file, tmp_path / "rec.png")
    assert png.read_bytes()[:4] == b"\x89PNG"
    _every_message_meets_its_channels_schema(mcap_file)


def _every_message_meets_its_channels_schema(mcap_file) -> None:
    """Read back with the mcap library: every key with a message of its own has that message's
    JSON Schema (not the bare object), and every message on it validates against it."""
    import jsonschema
    from mcap.reader import make_reader

    from services.keys import MESSAGE_OF_KEY

    validators: dict[int, jsonschema.protocols.Validator] = {}
    seen: dict[str, int] = {}
    with open(mcap_file, "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages():
            if channel.id not in validators:
                doc = json.loads(schema.data)
                assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
                suffix = channel.topic.removeprefix(KEYS.base + "/")
                if suffix in MESSAGE_OF_KEY:
                    assert schema.name == MESSAGE_OF_KEY[suffix].__name__ and doc.get("properties"), channel.topic
                validators[channel.id] = jsonschema.Draft202012Validator(doc)
            validators[channel.id].validate(json.loads(message.data))
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
    typed = [t for t in seen if t.removeprefix(KEYS.base + "/") in MESSAGE_OF_KEY]
    assert len(typed) >= 7, seen
    assert seen.get(KEYS.reset + "/rejected", 0) >= 1, seen  # the refused payload, under its own schema


def test_a_killed_recorders_file_is_read_and_recovered_but_for_its_last_second(session, tmp_path):
    """SIGKILL a recorder 3.5 s in: its file has no index, but `qspm record csv`'s reader reads
    it as far as its last whole chunk, which is at most a second (FLUSH_S) before the kill, and
    `qspm record recover` rewrites it so that mcap's indexed reader opens it."""
    from mcap.reader import make_reader

    from qspm.recordings import finished, recover, to_csv
    from services.recorder import FLUSH_S

    mcap_file = tmp_path / "killed.mcap"
    rec = _recorder(mcap_file)
    try:
        started = time.time()
        time.sleep(3.5)
        killed_at = time.time()
        rec.kill()
        rec.wait(timeout=10)
    finally:
        if rec.poll() is None:
            rec.kill()
        rec.stderr.close()
    assert not finished(mcap_file)
    to_csv(mcap_file, tmp_path / "csv")
    rows = (tmp_path / "csv" / (KEYS.encoders_js.replace("/", "__") + ".csv")).read_text().splitlines()
    assert len(rows) > 100
    out = recover(mcap_file)
    assert out["messages"] > 0 and not out["was_finished"] and finished(mcap_file)
    with open(mcap_file, "rb") as fh:
        reader = make_reader(fh)
        assert reader.get_summary() is not None
        stamps = [m.log_time / 1e9 for _s, c, m in reader.iter_messages() if c.topic == KEYS.encoders_js]
    assert stamps and stamps[-1] >= killed_at - FLUSH_S - 0.3, killed_at - stamps[-1]  # all but the last second
    span = stamps[-1] - max(stamps[0], started)
    assert len(stamps) >= 0.75 * 200 * span, (len(stamps), span)  # the 200 Hz feed, whole up to there


def test_qspm_plan_prints_one_reply_planned_here_or_remotely(session):
    """`qspm plan --json` prints the planner's reply itself, planned in-process or by the
    planner service (--remote): the same fields, the certificate included, the same path."""
    here = np.asarray(Q_C_DEG) + np.array([-8.0, 4.0, 6.0])
    outs = {}
    for remote in (False, True):
        args = ["plan", "--from", *map(str, here), "--json"] + (["--remote"] if remote else [])
        env = dict(os.environ, QSPM_CONNECT=ENDPOINT, QSPM_CACHE_DIR=str(TEST_CACHE))
        cmd = [sys.executable, "-m", "qspm", "--quiet", *args]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env, cwd=REPO)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        outs[remote] = json.loads(proc.stdout)
    local, there = outs[False], outs[True]
    assert local["remote"] is False and there["remote"] is True and "rtt_ms" in there
    assert set(local) - {"rtt_ms"} == set(there) - {"rtt_ms"}
    assert set(local["certificate"]) == set(there["certificate"]) and "spacing_deg" in local["certificate"]
    assert np.allclose(local["waypoints"], there["waypoints"]) and local["morphology"] == there["morphology"]
    assert local["waypoints_deg"][0] == pytest.approx(list(here))
    wire = {k: v for k, v in there.items() if k in PlanReply.__struct_fields__}
    wire["certificate"] = {k: v for k, v in wire["certificate"].items() if k != "spacing_deg"}
    decode(json.dumps(wire).encode(), PlanReply, JSON)  # the reply's own fields are the wire message


def test_a_second_orchestrator_stands_by_and_takes_over(session):
    """Two orchestrators on one device: exactly one runs each reset; when the leader goes,
    the other leads and the next reset succeeds."""
    import sys

    env = dict(os.environ, QSPM_CONNECT=ENDPOINT)
    extra = subprocess.Popen(
        [sys.executable, "-m", "services.orchestrator_service"], env=env, stderr=subprocess.PIPE, text=True
    )
    watch = Watch(session)
    try:
        t0 = time.monotonic()
        while "orchestrator" not in client.alive(session, KEYS) or time.monotonic() - t0 < 3:
            assert extra.poll() is None and time.monotonic() - t0 < 60
            time.sleep(0.2)
        rid = "two-orchestrators"
        assert reset(session, watch, rid, target=np.radians(TABLE1_DEG[1])).phase == "done"
        with watch.lock:
            planning = [st for st in watch.statuses if st.request_id == rid and st.phase == "planning"]
        assert len(planning) == 1, planning  # one orchestrator ran it
    finally:
        extra.terminate()
        _, err = extra.communicate(timeout=20)
        watch.close()
    events = [json.loads(line)["event"] for line in err.splitlines() if line.startswith("{")]
    # It led (and ran the reset), or stood by and said so when the request came.
    assert ("leading" in events) != ("standby_ignored" in events), events
    # Whichever led, the stack's own orchestrator leads now.
    assert reset(session, Watch(session), "after-takeover").phase == "done"


def test_fuzz_campaign_moves_nothing_and_kills_nothing(session, stack):
    """The CI campaign (the full one is `qspm fuzz`, 100 000 messages): hostile messages on
    every input key; no motion, every service alive throughout, no plan answered INTERNAL (a
    bug the service caught), a valid query answered after, memory before and after reported."""
    from qspm.fuzz import campaign as fuzz

    out = fuzz.campaign(session, KEYS, n=5000, seed=7, pids=stack.info["pids"])
    assert out["messages"] == 5000 and set(out["by_key"]) == {
        "reset",
        "estop",
        "state_command",
        "move_jp",
        "servo_jf",
        "plan",
    }
    assert out["max_joint_motion_deg"] <= fuzz.STILL_DEG, out
    assert not out["liveliness_lost"] and out["valid_query_after"], out
    assert (
        out["plan_replies"]["ok"] >= 0.99 * out["by_key"]["plan"]
    )  # answered (errors are answers; the last may be in flight)
    assert out["internal_errors"] == 0, out["internal_examples"]  # refusals, never a caught bug
    for name, kib in out["rss_kib_after"].items():
        assert kib is not None and kib < 2 * out["rss_kib_before"][name] + 64_000, (name, out)
    assert out["replayed"] and out["memory_growing"] == [], out[
        "rss_kib_series"
    ]  # sent twice, no growth the second time
    # The device still obeys a valid command after it.
    watch = Watch(session)
    try:
        assert reset(session, watch, "after-fuzz").phase == "done"
    finally:
        watch.close()


def test_a_service_is_ready_only_once_it_serves(stack):
    """The liveliness token (what clients wait for) comes after the service's own set-up:
    the orchestrator knows whether it leads (it subscribed to resets before that), the
    planner serves its replica key. Declared first, a reset put at once after `ready` was
    received by nobody (seen after an orchestrator restart in the Docker tests)."""
    logs = Path(stack.info["logs"])

    def order(service: str) -> list[str]:
        events = [
            json.loads(line) for line in (logs / f"{service}.log").read_text().splitlines() if line.startswith("{")
        ]
        return [e["event"] for e in events]

    orch = order("orchestrator")
    assert orch.index("ready") > min(orch.index(e) for e in ("leading", "standby") if e in orch), orch
    planner = order("planner")
    assert planner.index("ready") > planner.index("replica"), planner
    motor = order("motor")
    assert "ready" in motor and "start" in motor and motor.index("ready") > motor.index("start")
    # The real-time services froze their start-up heap on the way (drivers.realtime.
    # freeze_heap): tens of thousands of objects no full garbage collection walks again.
    for name in ("motor", "encoder", "planner", "orchestrator"):
        ready = read_events(logs / f"{name}.log", "ready")
        frozen = ready[-1]["heap_frozen"] if ready else None
        assert frozen is not None and (frozen > 10_000) == (name in ("motor", "encoder")), (name, ready)


def test_the_motion_path_runs_real_time_when_it_may(stack):
    """The simulated device, the motor and encoder services and the router run SCHED_FIFO at
    drivers.realtime's priorities (their Zenoh threads included) where the host allows it,
    and each says in its log what it got; the planner, orchestrator and recorder keep the
    ordinary policy. (Without CAP_SYS_NICE each must say so and keep running.)"""
    import os

    from drivers.realtime import PRIORITY

    logs = Path(stack.info["logs"])
    pids = stack.info["pids"]
    allowed = os.geteuid() == 0
    for name in ("sim", "motor", "encoder", "router"):
        pid = pids[name]
        threads = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
        if allowed:  # the main thread, and (services) the Zenoh threads it started after
            assert os.sched_getscheduler(pid) == os.SCHED_FIFO, name
            assert os.sched_getparam(pid).sched_priority == PRIORITY[name], name
            fifo = [t for t in threads if os.sched_getscheduler(t) == os.SCHED_FIFO]
            assert len(fifo) >= (1 if name == "sim" else 3), (name, len(fifo), len(threads))
        if name != "sim":
            said = read_events(logs / f"{name}.log", "priority")
            assert said and said[-1]["policy"] == ("fifo" if allowed else "other"), (name, said)
    for name in ("planner", "orchestrator", "recorder"):
        assert os.sched_getscheduler(pids[name]) == os.SCHED_OTHER, name
    # the motor service compiles moves on one thread below every other real-time one
    from services.move_compiler import COMPILER_FIFO

    compiler = read_events(logs / "motor.log", "move_compiler")
    assert compiler and compiler[-1]["policy"] == ("fifo" if allowed else "other"), compiler
    if allowed:
        tasks = [int(t) for t in os.listdir(f"/proc/{pids['motor']}/task")]
        lowest = [t for t in tasks if os.sched_getparam(t).sched_priority == COMPILER_FIFO]
        # (threads the compile starts inherit it: the BLAS pool numpy starts on its first product)
        assert lowest and COMPILER_FIFO < min(PRIORITY.values()), (lowest, PRIORITY)


def test_a_short_flood_is_accounted_for_and_the_estop_stops(session, stack):
    """The CI run of `qspm fuzz --flood` (the full one is 10 000 requests): 300 reset puts in a
    burst from a client of its own while a reset runs, an e-stop and five refused motor
    commands from this one meanwhile. The reset ends by the e-stop, the quick stop and the
    e-stop's delivery are timed, no other reset runs, and every command sent is counted
    (timed only when the motor logged each; after this module's junk it logs every 100th).
    (The accounting of every request is the CLI's, on a stack of its own: the counters it
    reads from the logs include this module's earlier bursts.)"""
    from qspm.fuzz import flood as fuzz

    out = fuzz.flood(stack.cfg, session, KEYS, Path(stack.info["logs"]), n=300, pids=stack.info["pids"])
    assert out["main_reset"] and out["main_reset"][-1] == "aborted:ESTOP", out
    assert out["estop_to_quick_stop_ms"] is not None and out["estop_delivery_ms"] is not None, out
    assert out["estop_line_wait_ms"] is not None and 0 <= out["estop_line_wait_ms"] <= out["estop_to_quick_stop_ms"], (
        out
    )
    assert out["others_ran"] == 0, out
    assert out["main_move_seen_before_burst"], out  # the burst came once the motor's state said the move runs
    cmd = out["command_delivery_ms"]
    assert cmd["sent"] == fuzz.COMMAND_PROBES and cmd["heard"] <= cmd["sent"], out
    assert (cmd["p50"] is None) == (cmd["heard"] < cmd["sent"]), out
    assert all(v is not None for v in out["rss_kib_after"].values()), out


def test_the_safety_campaign_judges_every_measured_state(session, stack):
    """`qspm bench safety` in short, on this module's stack: random resets (inside, near and
    outside A3, resets to Q_C), each measured state judged exactly. No state of a move
    certified in its execution tube was invalid or outside A3; every reset ended; the report
    holds every figure the long run gives."""
    from qspm.bench.safety import campaign_on

    time.sleep(ESTOP_HOLDOFF_S)
    out = campaign_on(session, Keys(load_config().dev), resets=4, seed=7)
    j = out["judged"]
    assert out["resets"] == 4 and sum(out["outcomes"].values()) == 4, out["outcomes"]
    assert j["states"] > 0 and out["samples"] >= j["states"], j
    assert j["invalid_in_tube_moves"] == 0, [r for r in out["rows"] if r["invalid_states"]]
    moved = out["moves_in_tube"] + out["moves_in_tube_beyond_a_start_zone"] + out["moves_curve_only"]
    assert moved == sum(r["tube_radius_deg"] is not None for r in out["rows"])
    assert all(r["phase"] in ("done", "failed", "aborted") for r in out["rows"]), out["rows"]


def test_the_latency_bench_runs_beside_its_fabric_floor(session, stack):
    """`qspm bench latency` in short, on this module's stack (it runs last: its e-stops leave
    the motors in FAULT): plan round trips and the bare queryable's, taken in turn, the
    reset, and the e-stop and stale-encoder stops. Nothing timed is asserted."""
    from qspm.bench.latency import stack_latency

    time.sleep(ESTOP_HOLDOFF_S)  # the flood test's e-stop holds resets off that long
    out = stack_latency(stack, session, n=10, estop_trials=3)
    assert out["ok"], out
    assert out["plan_rtt_ms"]["n"] == 10 and out["fabric_rtt_ms"]["n"] == 10, out
    assert 0 < out["fabric_rtt_ms"]["p50"] and 0 < out["plan_rtt_ms"]["p50"], out
    assert abs(out["plan_over_fabric_p50_ms"] - (out["plan_rtt_ms"]["p50"] - out["fabric_rtt_ms"]["p50"])) <= 0.002, out
    assert out["estop_to_quick_stop_ms"]["n"] >= 1 and out["stale_encoder_to_quick_stop_ms"]["n"] >= 1, out
