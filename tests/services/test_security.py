"""Only authorized clients move the device: the whole stack under mutual TLS and the router's
access control (services/access.py), driven by real sessions presenting real certificates."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from qspm.bench.foxglove_client import Foxglove
from qspm.harness import Running
from schemas.messages import (
    MSGPACK,
    Estop,
    MoveJp,
    OperatingState,
    PlanReply,
    PlanRequestMsg,
    ResetRequest,
    ResetStatus,
    ServoJf,
    StateCommand,
    decode,
    encode,
)
from services import certs, client
from services.access import ACL_FILE, GRANTS, acl_config
from services.config import load_config, with_endpoint
from services.keys import Keys
from services.log import read_events
from services.router import short_zid
from services.runtime import CertificateError, zenoh_config
from tests.conftest import TABLE1_DEG

PORT = 17463
GUARD_HZ = 200.0  # the router's optional flood guard, on in this lab (off by default)
ENDPOINT = f"tls/127.0.0.1:{PORT}"
KEYS = Keys("qspm1")
pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """A lab CA with an operator (alice) and two observers (bob, and local: the viz service's),
    and a stack using it, its recorder writing to `running.record`, its viz service serving
    Foxglove on a free port (`running.info["viz"]`)."""
    certs_dir = tmp_path_factory.mktemp("certs")
    certs.init(certs_dir, ["alice"], ["bob", "local"], ["localhost", "127.0.0.1"])
    old = os.environ.get("QSPM_CERTS")
    os.environ["QSPM_CERTS"] = str(certs_dir)
    try:
        record = tmp_path_factory.mktemp("recording") / "lab.mcap"
        running = Running(
            PORT,
            start_deg=list(TABLE1_DEG[0]),
            insecure=False,
            record=record,
            up_args=["--viz", "0", "--reset-rate", str(GUARD_HZ)],
        )
        with running:
            yield certs_dir, running
    finally:
        if old is None:
            os.environ.pop("QSPM_CERTS")
        else:
            os.environ["QSPM_CERTS"] = old


def cfg_as(certs_dir: Path, principal: str, endpoint: str = ENDPOINT):
    cfg = with_endpoint(load_config(), endpoint)
    return replace(cfg, security=replace(cfg.security, certs=str(certs_dir), principal=principal))


def open_as(certs_dir: Path, principal: str) -> zenoh.Session:
    return zenoh.open(zenoh_config(cfg_as(certs_dir, principal)))


class Feed:
    """The encoder feed and the motor state, as an observer sees them."""

    def __init__(self, session: zenoh.Session) -> None:
        self.lock = threading.Lock()
        self.q: list[np.ndarray] = []
        self.op: OperatingState | None = None
        self.subs = [
            session.declare_subscriber(KEYS.encoders_js, self._q),
            session.declare_subscriber(KEYS.operating_state, self._op),
        ]
        time.sleep(0.4)

    def _q(self, s) -> None:
        with self.lock:
            self.q.append(np.asarray(msgpack.unpackb(s.payload.to_bytes())["q"]))

    def _op(self, s) -> None:
        with self.lock:
            self.op = decode(s.payload.to_bytes(), OperatingState, "application/msgpack")

    def latest(self) -> np.ndarray:
        with self.lock:
            return self.q[-1].copy()

    def since(self, n: int) -> np.ndarray:
        with self.lock:
            return np.array(self.q[n:])

    def wait_op(self, predicate, timeout: float) -> None:
        """Until the latest motor state satisfies `predicate` (or the timeout)."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            with self.lock:
                if self.op is not None and predicate(self.op):
                    return
            time.sleep(0.02)

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()

    def __enter__(self) -> Feed:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def router_denials(running: Running) -> list[dict]:
    return read_events(Path(running.info["logs"]) / "router.log", "denied")


def test_the_access_control_denies_by_default_and_names_every_role():
    acl = acl_config({"motor": ["qspm-motor"], "operator": ["operator-a"], "observer": ["observer-b"]})
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert {s["id"] for s in acl["subjects"]} == {"motor", "operator", "observer", "everyone"}
    everyone = next(s for s in acl["subjects"] if s["id"] == "everyone")
    assert set(everyone["cert_common_names"]) == {"qspm-motor", "operator-a", "observer-b"}  # the e-stop
    observer_rules = [r for r in acl["rules"] if r["id"].startswith("observer-")]
    assert observer_rules and all(
        r["flows"] == ["egress"] or not {"put", "query", "liveliness_token"} & set(r["messages"])
        for r in observer_rules
    )
    with pytest.raises(ValueError, match="unknown roles"):
        acl_config({"admin": ["x"]})
    assert set(GRANTS) >= {"motor", "encoder", "planner", "orchestrator", "operator", "observer", "everyone"}


def test_a_missing_certificate_is_a_clear_error(tmp_path):
    with pytest.raises(CertificateError, match="qspm certs init"):
        zenoh_config(cfg_as(tmp_path, "operator-nobody"))


def test_clients_without_a_lab_certificate_cannot_connect(lab, tmp_path):
    certs_dir, _ = lab
    plain = with_endpoint(load_config(), f"tcp/127.0.0.1:{PORT}")  # no TLS at all
    with pytest.raises(zenoh.ZError):
        zenoh.open(zenoh_config(plain))
    no_client_cert = zenoh_config(cfg_as(certs_dir, "operator-alice"))  # the CA, but no certificate of ours
    for side in ("connect_certificate", "connect_private_key"):
        no_client_cert.insert_json5(f"transport/link/tls/{side}", "null")
    with pytest.raises(zenoh.ZError):
        zenoh.open(no_client_cert)
    other_lab = tmp_path / "other"  # a certificate from another CA, same common name
    certs.init(other_lab, ["alice"], [], ["127.0.0.1"])
    foreign = zenoh_config(cfg_as(other_lab, "operator-alice"))
    foreign.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(certs_dir / "ca.pem")))
    with pytest.raises(zenoh.ZError):
        zenoh.open(foreign)


def test_an_observer_moves_nothing_and_the_router_logs_it(lab):
    certs_dir, running = lab
    with open_as(certs_dir, "observer-bob") as observer, Feed(observer) as feed:
        assert feed.q, "an observer receives the encoder feed"
        q0 = feed.latest()
        n0 = len(feed.q)
        target = np.radians(TABLE1_DEG[1])
        # Valid, schema-correct commands that would move the device from anyone allowed to send them.
        observer.put(
            KEYS.reset, encode(ResetRequest(request_id="observer-reset", target=target.tolist())), encoding=MSGPACK
        )
        observer.put(KEYS.state_command, encode(StateCommand(command="enable")), encoding=MSGPACK)
        observer.put(
            KEYS.move_jp,
            encode(MoveJp(move_id="observer-move", waypoints=[q0.tolist(), target.tolist()])),
            encoding=MSGPACK,
        )
        observer.put(KEYS.servo_jf, encode(ServoJf(effort=[1.0, 1.0, 1.0])), encoding=MSGPACK)
        time.sleep(2.0)
        moved = np.abs(feed.since(n0) - q0).max()
        assert len(feed.since(n0)) > 20 and moved < math.radians(0.05), math.degrees(moved)
        with feed.lock:
            assert feed.op is not None and feed.op.state == "DISABLED"
    denied = {(d["principal"], d["key"]) for d in router_denials(running) if d["code"] == "ACCESS_DENIED"}
    for key in (KEYS.reset, KEYS.state_command, KEYS.move_jp, KEYS.servo_jf):
        assert ("observer-bob", key) in denied, (key, denied)


def test_the_recorder_alone_records_every_stream_at_its_rate(lab):
    """The stack's recorder, under mutual TLS and the generated access control, records every
    published stream at its rate, the pose and the motors' joint state included (nobody else
    subscribes to those by name). Read from its file as it is being written: the recorder
    writes a whole chunk at least every second."""
    from collections import defaultdict

    from qspm.recordings import messages

    _, running = lab
    time.sleep(3.5)  # whole chunks for the window below
    stamps: dict[str, list[float]] = defaultdict(list)
    for _schema, channel, message in messages(running.record):
        stamps[channel.topic].append(message.log_time / 1e9)
    end = max(stamps[KEYS.encoders_js])
    rates = {}
    for key in (KEYS.encoders_js, KEYS.arm_cp, KEYS.motors_js, KEYS.operating_state):
        t = np.array(stamps[key])
        rates[key] = float(((t > end - 2.5) & (t <= end - 0.5)).sum()) / 2.0
    assert rates[KEYS.encoders_js] >= 150 and rates[KEYS.arm_cp] >= 150, rates  # the 200 Hz feed and its pose
    assert rates[KEYS.motors_js] >= 15 and rates[KEYS.operating_state] >= 15, rates  # the motors' 20 Hz


def test_a_recording_opens_with_the_live_scene(lab, tmp_path):
    """`qspm record scene` on the lab's recording (still being written, so read as far as its
    last whole chunk): the recording's channels copied with their JSON Schemas, each message
    valid against its schema, and the viz service's scene channels drawn from its readings at
    the live rates, so the file opens in the same Foxglove layout."""
    import jsonschema

    from qspm.recordings import messages
    from tests.conftest import run_cli

    _, running = lab
    time.sleep(2.5)  # whole chunks with readings in them
    out = tmp_path / "scene.mcap"
    png = tmp_path / "scene.png"
    done = run_cli("record", "scene", str(running.record), "--out", str(out), "--png", str(png), "--json", timeout=120)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["boundary"] is True and png.stat().st_size > 20_000
    seen: dict[str, list] = {}
    schemas = {}
    for schema, channel, message in messages(out):
        assert schema is not None and len(schema.data) > 20, channel.topic  # a real schema on every channel
        seen.setdefault(channel.topic, []).append(message)
        schemas[channel.topic] = schema
    for key in (KEYS.encoders_js, KEYS.arm_cp, KEYS.motors_js, KEYS.operating_state):
        validate = jsonschema.Draft202012Validator(json.loads(schemas[key].data)).validate
        for m in seen[key][::10]:  # (the recorder's own test validates every message it writes)
            validate(json.loads(m.data))
    assert schemas["/scene/frames"].name == "foxglove.FrameTransforms"
    assert schemas["/joint_space/boundary"].name == "foxglove.PointCloud"
    assert any(b"solid/handle" in m.data for m in seen["/scene/mechanism"])
    readings = [m.log_time for m in seen[KEYS.encoders_js]]
    span = (readings[-1] - readings[0]) / 1e9
    assert len(seen["/scene/frames"]) >= 0.8 * span * 50, (
        len(seen["/scene/frames"]),
        span,
    )  # 50 Hz on the messages' clock


def test_a_wildcard_subscriber_gets_every_stream_at_its_rate(lab):
    """Under mutual TLS and the generated access control, an observer subscribed to
    `qspm/qspm1/**` (as the recorder is) alone receives every published stream, those nobody
    else subscribes to by name included (the pose and the motors' joint state): a publisher is
    told of wildcard subscribers (services/access.py, SUBSCRIBERS_SEEN)."""
    from collections import Counter

    certs_dir, _ = lab
    counts: Counter = Counter()
    lock = threading.Lock()

    def on_sample(sample) -> None:
        with lock:
            counts[str(sample.key_expr)] += 1

    with open_as(certs_dir, "observer-bob") as observer:
        sub = observer.declare_subscriber("qspm/qspm1/**", on_sample)
        try:
            time.sleep(1.0)  # the declaration reaches the publishers
            with lock:
                counts.clear()
            time.sleep(2.0)
            with lock:
                got = dict(counts)
        finally:
            sub.undeclare()
    rates = {k: got.get(k, 0) / 2.0 for k in (KEYS.encoders_js, KEYS.arm_cp, KEYS.motors_js, KEYS.operating_state)}
    assert rates[KEYS.encoders_js] >= 150 and rates[KEYS.arm_cp] >= 150, rates  # the 200 Hz feed and its pose
    assert rates[KEYS.motors_js] >= 15 and rates[KEYS.operating_state] >= 15, rates  # the motors' 20 Hz


def test_an_operator_resets_but_cannot_command_the_motors(lab):
    certs_dir, running = lab
    with open_as(certs_dir, "operator-alice") as operator, Feed(operator) as feed:
        out = client.reset_and_wait(operator, KEYS, np.radians(TABLE1_DEG[3]).tolist(), "paper", timeout=60)
        assert out.final is not None and out.final.phase == "done", out.final
        reply = client.plan(operator, KEYS, PlanRequestMsg(q0=list(np.radians(TABLE1_DEG[3]))), timeout=10)
        assert isinstance(reply, PlanReply), reply  # an operator may query plans
        q0, n0, home = feed.latest(), len(feed.q), np.radians(TABLE1_DEG[0]).tolist()
        operator.put(KEYS.state_command, encode(StateCommand(command="enable")), encoding=MSGPACK)
        operator.put(
            KEYS.move_jp, encode(MoveJp(move_id="operator-move", waypoints=[q0.tolist(), home])), encoding=MSGPACK
        )
        time.sleep(1.5)
        assert np.abs(feed.since(n0) - q0).max() < math.radians(0.05)
    denied = {(d["principal"], d["key"]) for d in router_denials(running)}
    assert ("operator-alice", KEYS.move_jp) in denied and ("operator-alice", KEYS.state_command) in denied


def test_every_principal_may_estop(lab):
    certs_dir, _ = lab
    with open_as(certs_dir, "operator-alice") as operator, open_as(certs_dir, "observer-bob") as observer:
        with Feed(observer) as feed:
            operator.put(
                KEYS.reset,
                encode(
                    ResetRequest(
                        request_id="estop-me", target=np.radians(TABLE1_DEG[0]).tolist(), strategy="synchronized"
                    )
                ),
                encoding=MSGPACK,
            )
            feed.wait_op(lambda op: op.is_busy, timeout=20)
            observer.put(KEYS.estop, encode(Estop(reason="observer saw a hand")), encoding=MSGPACK)
            feed.wait_op(lambda op: op.state == "FAULT", timeout=5)
            with feed.lock:
                assert feed.op is not None and feed.op.state == "FAULT" and not feed.op.is_busy
        time.sleep(1.2)  # the orchestrator's e-stop hold-off
        out = client.reset_and_wait(operator, KEYS, None, "synchronized", timeout=60)
        assert out.final is not None and out.final.phase == "done", out.final


def test_certs_init_writes_the_access_control_for_its_principals(tmp_path):
    out = certs.init(tmp_path, ["alice"], ["bob"], ["127.0.0.1"])
    acl = json.loads(
        "\n".join(line for line in (tmp_path / ACL_FILE).read_text().splitlines() if not line.startswith("//"))
    )
    names = {s["id"]: set(s["cert_common_names"]) for s in acl["subjects"]}
    assert names["operator"] == {"operator-alice"} and names["observer"] == {"observer-bob"}
    assert names["motor"] == {"qspm-motor"} and names["recorder"] == {"qspm-recorder"}
    assert "operator-alice" in names["everyone"] and out["access_control"] == str(tmp_path / ACL_FILE)


def test_a_burst_of_resets_is_rate_limited_at_the_router_and_counted(lab):
    """The router's optional flood guard (services/router.py, on in this lab): 2 000 reset
    requests in one burst from an operator's session reach the orchestrator at the guard's
    per-session rate; the router logs the rest as `rate_limited` with the operator's principal
    and a count; of those that reach it, the orchestrator's admission answers RATE_LIMITED
    beyond the client's bucket (up to its answer budget, the rest counted); a reset from
    another session meanwhile still gets its answer; nothing moves."""
    certs_dir, running = lab
    n = 2000
    outside = [math.radians(179.0)] * 3  # schema-valid, outside the joint box: answered, never moved to
    heard: dict[str, str] = {}
    lock = threading.Lock()

    def on_status(sample: zenoh.Sample) -> None:
        st = decode(sample.payload.to_bytes(), ResetStatus, MSGPACK)
        with lock:
            heard.setdefault(st.request_id, st.phase)

    with open_as(certs_dir, "operator-alice") as operator, Feed(running.session) as feed:
        sub = running.session.declare_subscriber(KEYS.reset_status, on_status)
        try:
            q0, n0 = feed.latest(), len(feed.q)
            before = sum(
                e.get("count", 1) for e in read_events(Path(running.info["logs"]) / "router.log", "rate_limited")
            )
            t0 = time.monotonic()
            for i in range(n):
                operator.put(
                    KEYS.reset,
                    encode(ResetRequest(request_id=f"burst-{i}", target=outside)),
                    encoding=MSGPACK,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                )
            burst_s = time.monotonic() - t0
            running.session.put(
                KEYS.reset, encode(ResetRequest(request_id="other-session", target=outside)), encoding=MSGPACK
            )
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and "other-session" not in heard:
                time.sleep(0.05)
            time.sleep(2.5)  # the router's counts are flushed once a second
        finally:
            sub.undeclare()
        moved = np.abs(feed.since(n0) - q0).max()
    assert "other-session" in heard
    answered = sum(1 for k in heard if k.startswith("burst-"))
    assert 1 <= answered <= GUARD_HZ * (burst_s + 0.2) + 2 < n / 4, (answered, burst_s)  # the rate, while it lasts
    limited = [e for e in read_events(Path(running.info["logs"]) / "router.log", "rate_limited")]
    assert {e["principal"] for e in limited} == {"operator-alice"} and all(e["code"] == "RATE_LIMITED" for e in limited)
    dropped = sum(e.get("count", 1) for e in limited) - before
    # what reached the orchestrator was answered, or refused over the answer budget and counted
    # (its rate_limited line: the first ten, then every 100th, so up to 99 short)
    admitted_log = read_events(Path(running.info["logs"]) / "orchestrator.log", "rate_limited")
    unanswered = max([e["unanswered_total"] for e in admitted_log], default=0)
    assert n - answered - unanswered - 100 <= dropped <= n - answered, (dropped, answered, unanswered)
    assert moved < math.radians(0.05)


def test_a_short_zid_is_what_zenoh_prints_for_a_face():
    """zenoh names a face by its zid's four most significant bytes in hex, leading zeros
    dropped (its own tests' examples, and a zid whose first digit is 0)."""
    assert short_zid("a1b2c3d4e5f6") == "a1b2c3d4" and short_zid("a1b2") == "a1b2"
    assert short_zid("0ae7ab2e65f4509345161c1b6e90ee79") == "ae7ab2e"
    assert short_zid("134d093f85647859bd496a403fc3c5ed") == "134d093f"


@pytest.mark.timeout(120)
def test_qspm_up_never_replaces_part_of_a_lab(tmp_path):
    """A certificates directory with a lab CA but no access control (or the reverse) is an
    incomplete lab: `qspm up` refuses it with a structured error and leaves the CA as it was
    (a new CA would invalidate every certificate the old one signed), starting nothing."""
    import os
    import subprocess
    import sys

    from services.access import ACL_FILE

    for keep in ("ca.pem", ACL_FILE):
        certs = tmp_path / keep.split(".")[0]
        certs.mkdir()
        (certs / keep).write_text("the lab's own\n")
        env = dict(os.environ, QSPM_CERTS=str(certs))
        out = subprocess.run(
            [sys.executable, "-m", "qspm", "--quiet", "up", "--port", "17499"],
            env=env,
            capture_output=True,
            text=True,
            timeout=90,
        )
        assert out.returncode == 2, out
        assert "CONFIG_ERROR" in out.stdout + out.stderr and "incomplete lab" in out.stdout + out.stderr, out
        assert (certs / keep).read_text() == "the lab's own\n"
        assert sorted(p.name for p in certs.iterdir()) == [keep]


def test_foxglove_sees_the_device_live_through_the_viz_service(lab):
    """The stack's viz service (qspm up --viz), under mutual TLS as an observer: a Foxglove
    client sees every published key as a JSON channel with its message's schema (each message
    valid against it), the scene's channels in Foxglove's own schemas, the solids in their
    frames and A3's boundary, joint states at 50 Hz or more, and after a reset, its path in
    joint space and its phases in the log."""
    import jsonschema

    certs_dir, running = lab
    url = running.info["viz"]
    assert url.startswith("ws://127.0.0.1:")
    fox = Foxglove(url)
    try:
        fox.pump(1.0)
        for key, name in (
            (KEYS.encoders_js, "EncodersMeasuredJs"),
            (KEYS.arm_cp, "ArmMeasuredCp"),
            (KEYS.motors_js, "MotorsMeasuredJs"),
            (KEYS.operating_state, "OperatingState"),
        ):
            ch = fox.topic(key)
            assert (ch["encoding"], ch["schemaName"], ch["schemaEncoding"]) == ("json", name, "jsonschema"), ch
            assert json.loads(ch["schema"])["title"] == name
        scene = {
            "/scene/mechanism": "foxglove.SceneUpdate",
            "/scene/frames": "foxglove.FrameTransforms",
            "/joint_space/boundary": "foxglove.PointCloud",
            "/joint_space/scene": "foxglove.SceneUpdate",
            "/log": "foxglove.Log",
        }
        for topic, schema in scene.items():
            assert fox.topic(topic)["schemaName"] == schema
        fox.subscribe_all()
        fox.pump(2.0)
        assert len(fox.got.get(KEYS.encoders_js, [])) >= 2.0 * 50  # joint states at 50 Hz or more
        for key in (KEYS.encoders_js, KEYS.operating_state):
            schema = json.loads(fox.topic(key)["schema"])
            for _, data in fox.got[key][:50]:
                jsonschema.validate(json.loads(data), schema)
        assert any(b"solid/handle" in data for _, data in fox.got["/scene/mechanism"])  # the solids, sent on subscribe
        assert any(b"closest_text" in data for _, data in fox.got["/scene/mechanism"])  # the closest pair
        assert len(fox.got["/scene/frames"]) >= 20 and b"solid/proximal_A" in fox.got["/scene/frames"][-1][1]
        assert fox.got["/joint_space/boundary"] and len(fox.got["/joint_space/boundary"][0][1]) > 100_000
        here = np.asarray(json.loads(fox.got[KEYS.encoders_js][-1][1])["q"])
        with open_as(certs_dir, "operator-alice") as operator:  # a short reset: 3 degrees on one joint
            target = (here + np.radians([3.0, 0.0, 0.0])).tolist()
            box: dict = {}
            resetting = threading.Thread(
                target=lambda: box.setdefault(
                    "out", client.reset_and_wait(operator, KEYS, target, "synchronized", timeout=60)
                )
            )
            resetting.start()
            for _ in range(700):  # the client reads meanwhile, as Foxglove does (bounded: 70 s)
                fox.pump(0.1)
                if not resetting.is_alive():
                    break
            resetting.join(timeout=5)
            out = box.get("out")
            assert out is not None and out.final is not None and out.final.phase == "done", out
        done = time.monotonic()
        fox.pump(0.5)
        after = [data for t, data in fox.got["/joint_space/scene"] if t > done]
        assert after and b"path" in after[-1] and b"measured" in after[-1]
        setpoint = fox.topic(KEYS.motors_setpoint)  # advertised from the start; published while the move ran
        assert setpoint["schemaName"] == "MotorsSetpointJs"
        points = [json.loads(data) for _, data in fox.got.get(KEYS.motors_setpoint, [])]
        assert len(points) >= 3, len(points)
        for p in points:
            jsonschema.validate(p, json.loads(setpoint["schema"]))
        assert np.abs(np.asarray(points[-1]["position"]) - np.asarray(target)).max() < math.radians(0.5)
        assert any(b"done" in data for _, data in fox.got["/log"])
    finally:
        fox.close()


def test_the_viz_service_presents_only_an_observers_certificate(tmp_path):
    """Over TLS the viz service refuses to start as anyone but an observer (it can move nothing)."""
    out = subprocess.run(
        [sys.executable, "-m", "services.viz_service", "-e", ENDPOINT, "--as", "operator-alice", "--port", "0"],
        capture_output=True,
        text=True,
        timeout=60,
        env=dict(os.environ, QSPM_CERTS=str(tmp_path)),
    )
    assert out.returncode == 2 and "observer" in out.stderr, out.stderr
