"""Drivers over real pseudo-terminals and the simulated device as a real process."""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
import tty

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.config import load_device
from drivers.drive_model import trapezoid_time
from drivers.encoder import EncoderDriver
from drivers.encoder_protocol import SEQ_MOD, format_frame
from drivers.modbus_link import MotorError, MotorFault
from drivers.motors import JointFrame, MotorBus
from drivers.probe import board_rate
from drivers.sc040b import MODE_OFF, MODE_POSITION_RAMP, MODE_QUICK_STOP, MODE_TORQUE, REGISTERS
from planner.geometry import load_geometry
from tests.conftest import REPO, TABLE1_DEG, run_cli

DEVICE = load_device()
SIM_PROCS: list[subprocess.Popen] = []  # the sim fixture's process (to stop it for a moment)


def _pty():
    master, slave = os.openpty()
    tty.setraw(slave)
    return master, slave, os.ttyname(slave)


def _poll_until(drv, n_frames, timeout=3.0):
    got, t0 = [], time.monotonic()
    while len(got) < n_frames and time.monotonic() - t0 < timeout:
        got += drv.poll(0.02)
    return got


def test_encoder_driver_reads_frames_over_a_pty():
    master, slave, path = _pty()
    drv = EncoderDriver(path, DEVICE.encoders)
    try:
        drv.poll(0.01)  # open the port first: pyserial flushes what arrived before
        assert drv.connected
        counts = DEVICE.encoders.calibration.counts(np.radians([-71.4, 16.1, -74.4, 10.0]))
        os.write(master, b"garbage" + b"".join(format_frame(i, 5000 * i, counts) for i in range(10)))
        got = _poll_until(drv, 10)
        assert [s.seq for s in got] == list(range(10))
        assert np.allclose(np.degrees(got[-1].angles), [-71.4, 16.1, -74.4, 10.0], atol=360 / 4096)
        assert drv.stats()["garbage_bytes"] == 7 and not drv.stale()
    finally:
        drv.close()
        os.close(master)
        os.close(slave)


def test_encoder_driver_survives_unplug_and_replug(tmp_path):
    link = tmp_path / "ttyQSPM"
    master, slave, path = _pty()
    link.symlink_to(path)
    drv = EncoderDriver(str(link), DEVICE.encoders, backoff_min=0.01, backoff_max=0.05)
    try:
        drv.poll(0.01)
        os.write(master, b"".join(format_frame(i, i, (1, 2, 3, 4)) for i in range(5)))
        assert len(_poll_until(drv, 5)) == 5
        os.close(master)  # unplug: the port errors out
        os.close(slave)
        t0 = time.monotonic()
        while drv.connected and time.monotonic() - t0 < 2:
            drv.poll(0.02)
        assert not drv.connected and drv.stats()["disconnects"] == 1
        time.sleep(0.15)
        assert drv.stale()  # no data: motion must stop
        master, slave, path = _pty()  # replug: the device comes back under the same name
        link.unlink()
        link.symlink_to(path)
        t0 = time.monotonic()
        while not drv.connected and time.monotonic() - t0 < 2:
            drv.poll(0.02)
        assert drv.connected and drv.stats()["reconnects"] == 1
        drv.poll(0.01)
        os.write(master, b"".join(format_frame(100 + i, i, (5, 6, 7, 8)) for i in range(5)))
        got = _poll_until(drv, 5)
        assert [s.seq for s in got] == [100, 101, 102, 103, 104]
        assert drv.stats()["seq_gaps"] == 0  # a restart after reconnect is not a gap
    finally:
        drv.close()
        for fd in (master, slave):
            try:
                os.close(fd)
            except OSError:
                pass


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    """`qspm sim` as a real process, started at Table 1 trial 1; stopped with SIGTERM."""
    ports_file = tmp_path_factory.mktemp("sim") / "ports.json"
    start = [str(x) for x in TABLE1_DEG[0]]
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "qspm",
            "--quiet",
            "sim",
            "--start",
            *start,
            "--ports",
            str(ports_file),
            "--json",
            "--encoder-tcp",
            "0",
            "--modbus-tcp",
            "0",
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    SIM_PROCS.append(proc)
    try:
        t0 = time.monotonic()
        while not ports_file.exists() and time.monotonic() - t0 < 60:
            assert proc.poll() is None, proc.stderr.read()
            time.sleep(0.05)
        assert ports_file.exists(), "the simulator did not start"
        yield json.loads(ports_file.read_text()), ports_file
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


@pytest.fixture(params=["pty", "tcp"])
def line(request, sim):
    """The device's two lines as a client opens them: pseudo-terminals, or the same faces
    over TCP (socket:// URLs: pyserial for the encoders, RTU frames over TCP for Modbus)."""
    ports, _ = sim
    if request.param == "pty":
        return {"encoder": ports["encoder"], "modbus": ports["modbus"]}
    assert ports["encoder_tcp"].startswith("socket://127.0.0.1:") and ports["modbus_tcp"].startswith("socket://")
    return {"encoder": ports["encoder_tcp"], "modbus": ports["modbus_tcp"]}


def test_sim_encoders_read_the_start_pose(line):
    ports = line
    drv = EncoderDriver(ports["encoder"], DEVICE.encoders)
    try:
        got = _poll_until(drv, 20)
        assert len(got) >= 20 and drv.parser.stats.bad_frames == 0
        assert np.allclose(np.degrees(got[-1].angles[:3]), TABLE1_DEG[0], atol=360 / 4096)
    finally:
        drv.close()


def _bus(ports):
    from planner.geometry import load_geometry

    g = load_geometry()
    return MotorBus(ports["modbus"], DEVICE.motors, JointFrame.of(g.q_home, g.joint_lower, g.joint_upper)), g


def test_modbus_read_write_and_ramp_move_timing(line):
    ports = line
    bus, g = _bus(ports)
    with bus:
        for joint in range(3):
            assert bus.read(bus.slave(joint), "error") == 0
        joint = 1
        bus.configure(joint)
        assert bus.read(bus.slave(joint), "ramp_speed_max") == bus.limits.ramp_speed_raw
        half = bus.limits.ramp_accel_raw // 2
        bus.write_run(bus.slave(joint), {"ramp_accel_max": half, "ramp_decel_max": half})  # 353-354 in one frame
        assert bus.read_block(bus.slave(joint), "ramp_accel_max", 2) == [half, half]
        bus.configure(joint)
        start = bus.state(joint)["position"]
        assert math.isclose(math.degrees(start), TABLE1_DEG[0][joint], abs_tol=0.01)
        bus.set_mode(joint, MODE_POSITION_RAMP)
        target = start + math.radians(4.0)
        v, a = bus.limits.joint_speed(DEVICE.motors.gear_ratio), bus.limits.joint_accel(DEVICE.motors.gear_ratio)
        predicted = trapezoid_time(target - start, v, a)
        t0 = time.monotonic()
        bus.move_to(joint, target)
        while not bus.read(bus.slave(joint), "status") & 1 and time.monotonic() - t0 < 10:
            pass
        elapsed = time.monotonic() - t0
        st = bus.state(joint)
        # at rest within a motor count of the target (the servo loop's hold band, half a count)
        assert abs(bus.joint_to_counts(joint, st["position"]) - bus.joint_to_counts(joint, target)) <= 1
        assert st["velocity"] == 0
        still = bus.motion(joint)  # the 20 Hz feed's one-exchange read: the same registers
        assert set(still) == {"position", "velocity", "torque_mNm"}
        assert (still["position"], still["velocity"]) == (st["position"], 0)
        # The twin runs the drive's trapezoid: the move takes the predicted time (loose
        # bounds: the machine is shared; the benchmark-like number is `drivers probe`).
        assert 0.8 * predicted < elapsed < 1.5 * predicted + 0.3
        bus.move_to(joint, start)
        t0 = time.monotonic()  # back at the start before the next test (the device is shared)
        while not bus.read(bus.slave(joint), "status") & 1 and time.monotonic() - t0 < 10:
            time.sleep(0.01)


def test_out_of_range_commands_are_refused_before_sending(sim):
    ports, _ = sim
    bus, g = _bus(ports)
    with bus:
        s = bus.slave(0)
        before = bus.read(s, "target")
        with pytest.raises(MotorError) as err:
            bus.move_to(0, float(g.joint_upper[0]) + 0.1)
        assert err.value.code == "OUT_OF_RANGE"
        for name, value in (("mode", 7), ("ramp_speed_max", bus.limits.ramp_speed_raw + 1), ("torque_max", 500)):
            with pytest.raises(MotorError):
                bus.write(s, name, value)
        with pytest.raises(MotorError):
            bus.set_torque(0, 5.0)  # far beyond 100 mNm at the motor
        with pytest.raises(MotorError):
            bus.move_to(0, float("nan"))
        assert bus.read(s, "target") == before  # nothing reached the drive
        # The raw register path is checked in the same place: a position target beyond the
        # joint range, a torque target beyond the torque limit, a slave not on this bus.
        bus.set_mode(0, MODE_POSITION_RAMP)
        far = bus.joint_to_counts(0, float(g.joint_upper[0]) + 0.01)
        with pytest.raises(MotorError) as err:
            bus.write(s, "target", far)
        assert err.value.code == "OUT_OF_RANGE" and "range" in str(err.value)
        with pytest.raises(MotorError) as err:
            bus.set_torque(0, 0.1)  # not in torque mode
        assert err.value.code == "INVALID_STATE"
        bus.enable_torque(0)  # off, zero torque target, torque mode
        with pytest.raises(MotorError):
            bus.write(s, "target", 32767)  # full torque: beyond the 100 mNm limit
        with pytest.raises(MotorError):
            bus.write(99, "mode", 0)
        with pytest.raises(MotorError) as err:  # 351 and 353 are not neighbours
            bus.write_run(s, {"ramp_speed_max": 1, "ramp_accel_max": 1})
        assert err.value.code == "NOT_WRITABLE"
        with pytest.raises(MotorError) as err:
            bus.write_run(s, {"ramp_accel_max": 1, "ramp_decel_max": bus.limits.ramp_accel_raw + 1})
        assert err.value.code == "OUT_OF_RANGE"
        assert bus.read(s, "target") == 0
        bus.disable(0)


def test_silent_drive_is_a_fault(line):
    ports = line
    from dataclasses import replace

    cfg = replace(DEVICE.motors, slave_ids=(1, 2, 99), timeout_s=0.05, retries=1)
    bus = MotorBus(ports["modbus"], cfg, JointFrame.of((0, 0, 0), (-1, -1, -1), (1, 1, 1)))
    with bus, pytest.raises(MotorFault) as err:
        bus.read(bus.slave(2), "status")
    assert err.value.code == "NO_ANSWER" and err.value.slave == 99


class LateSlave:
    """A Modbus RTU slave on a pseudo-terminal that answers read-holding-registers requests
    (every register reads 7) `delay_s` after they came, the first one `late_s` after: the
    late answer a loaded host's drive or bridge gives after the master has timed out.
    Requests are cut by their length (functions 3 and 6: 8 bytes, 16: 9 + its byte count);
    `_answer` returning None answers nothing."""

    def __init__(self, late_s: float, delay_s: float) -> None:
        self.master, self.slave_fd, self.path = _pty()
        self.late_s, self.delay_s = late_s, delay_s
        self.requests = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    @staticmethod
    def _read_answer(request: bytes, value: int) -> bytes:
        """The answer to a read-holding-registers request: every register reads `value`."""
        from pymodbus.framer import FramerRTU

        count = int.from_bytes(request[4:6], "big")
        body = bytes([request[0], 3, 2 * count]) + b"".join(value.to_bytes(2, "big") for _ in range(count))
        return body + FramerRTU.compute_CRC(body).to_bytes(2, "big")

    def _answer(self, request: bytes) -> bytes | None:
        return self._read_answer(request, 7)

    def _serve(self) -> None:
        import select

        pending = b""
        while not self._stop.is_set():
            if not select.select([self.master], [], [], 0.05)[0]:
                continue
            try:
                pending += os.read(self.master, 256)
            except OSError:
                return
            while len(pending) >= 8:
                size = 9 + pending[6] if pending[1] == 16 else 8
                if len(pending) < size:
                    break
                request, pending = pending[:size], pending[size:]
                self.requests += 1
                answer = self._answer(request)
                if answer is not None:
                    delay = self.late_s if self.requests == 1 else self.delay_s
                    threading.Timer(delay, os.write, (self.master, answer)).start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        for fd in (self.master, self.slave_fd):
            with contextlib.suppress(OSError):
                os.close(fd)


def test_a_late_answer_is_never_read_as_the_next_requests():
    """The first read (one register) times out and its answer comes late, while the next
    read (four registers) waits for its own: the late answer must be drained, not taken for
    the second one (it was, and the motor service crashed on the short answer)."""
    from dataclasses import replace

    # The late answer comes 20 ms after the timeout, before the next request's own (100 ms
    # after it, 100 ms inside the timeout: margin for a loaded host; 80 ms of 100 failed once
    # in a full run beside an image build).
    cfg = replace(DEVICE.motors, timeout_s=0.2, retries=0)
    line = LateSlave(late_s=0.22, delay_s=0.1)
    bus = MotorBus(line.path, cfg, JointFrame.of((0, 0, 0), (-1, -1, -1), (1, 1, 1)))
    try:
        with bus:
            with pytest.raises(MotorFault) as err:
                bus.read(bus.slave(0), "mode")
            assert err.value.code == "NO_ANSWER"
            assert bus.read_block(bus.slave(0), "position", 4) == [7, 7, 7, 7]
            assert bus.state(0)["mode"] == 7  # and the line is in step again
    finally:
        line.close()


def test_drivers_probe_cli(sim):
    _, ports_file = sim
    proc = run_cli(
        "drivers", "probe", "--ports", str(ports_file), "--seconds", "1", "--joint", "2", "--json", timeout=60
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = json.loads(proc.stdout)
    assert set(out) >= {"ok", "encoder_hz", "bad_frames", "modbus_rtt_ms", "move"}
    assert out["ok"] and out["bad_frames"] == 0
    rate = out["encoder_rate"]  # by the board's clock: the nominal rate, however the host read the frames
    assert abs(out["encoder_hz"] - DEVICE.encoders.rate_hz) <= 0.02 * DEVICE.encoders.rate_hz, rate
    assert rate["bursts"] == 0 and rate["lost_frames"] == 0, rate
    assert set(out["modbus_rtt_ms"]) == {"p50", "p99"}
    mv = out["move"]
    assert set(mv) >= {"deg", "predicted_s", "measured_s", "final_error_deg"}
    assert abs(mv["final_error_deg"]) <= 360 / 4096  # within one encoder count


def test_the_simulated_board_keeps_its_clock_through_a_stall(sim):
    """A real board's timer keeps its period whatever the host does. The simulated board,
    stopped for 0.3 s (SIGSTOP), then delivers the frames it owes late, stamped on its own
    grid, as a board behind a USB link would: its clock shows no gap and no burst, and no
    frame is lost. Stopped for longer than its backlog (0.5 s), it loses the frames it could
    not have buffered: a gap in the sequence numbers, never in the clock's period."""
    ports, _ = sim
    pid = SIM_PROCS[-1].pid
    drv = EncoderDriver(ports["encoder"], DEVICE.encoders)
    try:
        for stall_s, lost in ((0.3, False), (0.9, True)):
            got = _poll_until(drv, 20)
            os.kill(pid, signal.SIGSTOP)
            time.sleep(stall_s)
            os.kill(pid, signal.SIGCONT)
            t_end = time.monotonic() + 1.0
            while time.monotonic() < t_end:
                got += drv.poll(0.02)
            rate = board_rate([s.seq for s in got], [s.t_us for s in got], DEVICE.encoders.rate_hz)
            assert rate["bursts"] == 0 and rate["gaps"] == 0 and rate["hz"] == DEVICE.encoders.rate_hz, rate
            assert (rate["lost_frames"] > 0) == lost, (stall_s, rate)
    finally:
        drv.close()


def test_the_simulated_drives_keep_their_time_through_a_stall(sim):
    """A drive runs on its own firmware whatever the host does. The simulator, stopped for
    0.5 s (SIGSTOP) while a joint cruises, catches up on that time when it runs again: the
    first reading after it shows the joint where its trapezoid is by then, not half a second
    behind it (the monitor would take that lag for a hand on the handle)."""
    ports, _ = sim
    pid = SIM_PROCS[-1].pid
    bus, _ = _bus(ports)
    joint = 2
    with bus:
        bus.configure(joint)
        start = bus.state(joint)["position"]
        bus.set_mode(joint, MODE_POSITION_RAMP)
        v, a = bus.limits.joint_speed(DEVICE.motors.gear_ratio), bus.limits.joint_accel(DEVICE.motors.gear_ratio)
        distance = math.radians(14.0)  # at its ramp speed from v / a s to 2 s, so cruising after the stall
        try:
            t0 = time.monotonic()
            bus.move_to(joint, start + distance)
            time.sleep(0.1)
            os.kill(pid, signal.SIGSTOP)
            time.sleep(0.5)
            os.kill(pid, signal.SIGCONT)
            time.sleep(0.05)  # the simulator's first physics step after the stall
            moved = bus.state(joint)["position"] - start
            elapsed = time.monotonic() - t0
        finally:
            os.kill(pid, signal.SIGCONT)
        cruising_since = v / (2 * a)  # a trapezoid in cruise is at v (t - v / 2a)
        assert v / a < elapsed < distance / v, elapsed
        lag = elapsed - (cruising_since + moved / v)
        assert -0.1 < lag < 0.15, (lag, elapsed, math.degrees(moved))  # 0.45 s when the stall was lost
        t0 = time.monotonic()
        while not bus.read(bus.slave(joint), "status") & 1 and time.monotonic() - t0 < 10:
            time.sleep(0.01)
        bus.move_to(joint, start)  # back at the start before the next test (the device is shared)
        t0 = time.monotonic()
        while not bus.read(bus.slave(joint), "status") & 1 and time.monotonic() - t0 < 10:
            time.sleep(0.01)


@given(
    n=st.integers(40, 400),
    hz=st.sampled_from([100.0, 200.0, 500.0]),
    start=st.integers(0, SEQ_MOD - 1),
    lost=st.lists(st.integers(1, 8), max_size=3),
    burst=st.booleans(),
)
def test_board_rate_is_read_from_the_boards_clock(n, hz, start, lost, burst):
    period_us = 1e6 / hz
    seqs = list(range(start, start + n))
    t = [round(k * period_us) for k in range(n)]
    for k in lost:  # frames lost on the line: the sequence skips, the clock goes on
        seqs, t = seqs[: len(seqs) // 2] + seqs[len(seqs) // 2 + k :], t[: len(t) // 2] + t[len(t) // 2 + k :]
    if burst:  # a frame that came too soon after the one before it
        t[1] = t[0] + 1
    rate = board_rate([s % SEQ_MOD for s in seqs], [int(x) % SEQ_MOD for x in t], hz)
    if len(seqs) > 2:
        assert abs(rate["hz"] - hz) <= 0.01 * hz
    assert rate["lost_frames"] == n - len(seqs)
    assert rate["bursts"] == int(burst) and rate["gaps"] == int(burst)  # (the burst's next interval is long)


def test_probe_with_bad_ports_file_is_a_structured_error(tmp_path):
    bad = tmp_path / "p.json"
    bad.write_text("{}")
    proc = run_cli("drivers", "probe", "--ports", str(bad), "--json")
    assert proc.returncode == 2 and json.loads(proc.stdout)["error"]["code"] == "INVALID_REQUEST"
    proc = run_cli("sim", "--start", "400", "0", "0", "--json")
    assert proc.returncode == 2 and json.loads(proc.stdout)["error"]["code"] == "INVALID_REQUEST"


def test_twin_torque_mode_and_quick_stop():
    """Physics of the twin without ports: torque accelerates the joint, quick stop brakes it."""
    from drivers.sc040b import MODE_QUICK_STOP, REGISTERS, to_words
    from drivers.sim.twin import MechanismTwin
    from planner.geometry import load_geometry

    g = load_geometry()
    twin = MechanismTwin(g, DEVICE, g.q_home.copy())
    assert twin.write_register(0, REGISTERS["mode"].number, [MODE_TORQUE]) is None
    raw = int(50 / DEVICE.motors.full_torque_mNm * 32767)  # 50 mNm at the motor
    assert twin.write_register(0, REGISTERS["target"].number, to_words(raw, REGISTERS["target"])) is None
    for _ in range(200):
        twin.step(0.001)
    assert twin.qd[0] > 0.1 and twin.q[0] > g.q_home[0]
    assert twin.write_register(0, REGISTERS["mode"].number, [MODE_QUICK_STOP]) is None
    for _ in range(2000):
        twin.step(0.001)
    assert twin.qd[0] == 0.0
    assert twin.write_register(0, REGISTERS["mode"].number, [7]) == "ILLEGAL_VALUE"
    assert twin.write_register(0, REGISTERS["status"].number, [1]) == "ILLEGAL_ADDRESS"  # read-only
    twin.update_passive()
    assert math.isfinite(twin.theta2c)


def test_bus_enable_disable_quick_stop(sim):
    from drivers.sc040b import MODE_QUICK_STOP

    ports, _ = sim
    bus, _ = _bus(ports)
    with bus:
        bus.enable_torque(2)
        assert bus.read(bus.slave(2), "mode") == MODE_TORQUE and bus.read(bus.slave(2), "target") == 0
        assert bus.quick_stop_all() == []
        assert all(bus.read(bus.slave(j), "mode") == MODE_QUICK_STOP for j in range(3))
        bus.disable(2)
        assert bus.read(bus.slave(2), "mode") == MODE_OFF
        with pytest.raises(MotorFault, match="STOP_LATCHED|quick-stopped"):  # the stop latch: no motion until cleared
            bus.enable_position(2)
        assert bus.read(bus.slave(2), "mode") == MODE_OFF  # refused before sending
        bus.clear_stops()  # the controller enables again on purpose
        bus.enable_position(2)


@pytest.mark.parametrize("broadcast", [True, False])
def test_quick_stop_all_by_broadcast_or_drive_by_drive(line, broadcast):
    """The e-stop's fast path, one broadcast frame (id 0) over the real line (pty and TCP),
    reaches every drive (read back, nobody told twice); without it, three exchanges."""
    from dataclasses import replace

    from drivers.sc040b import MODE_QUICK_STOP

    g = load_geometry()
    cfg = replace(DEVICE.motors, broadcast_quick_stop=broadcast)
    with MotorBus(line["modbus"], cfg, JointFrame.of(g.q_home, g.joint_lower, g.joint_upper)) as bus:
        for j in range(3):
            bus.enable_position(j)
        assert bus.quick_stop_all() == []
        assert all(bus.read(bus.slave(j), "mode") == MODE_QUICK_STOP for j in range(3))
        assert bus.last_quick_stop["retold"] == (0 if broadcast else 3)
        assert (bus.last_quick_stop["broadcast_ts"] is not None) == broadcast
        for j in range(3):
            bus.disable(j)


def test_a_broadcast_with_a_bad_crc_is_ignored(sim):
    """A corrupted broadcast moves no drive into quick stop, so the read-back catches it and
    tells each drive on its own."""
    from drivers.sc040b import MODE_OFF, MODE_QUICK_STOP

    ports, _ = sim
    bus, _ = _bus(ports)
    with bus:
        for j in range(3):
            bus.disable(j)
        bad = bytes([0, 6, 0x01, 0x8F, 0, MODE_QUICK_STOP, 0xDE, 0xAD])  # register 400, mode 5, wrong CRC
        bus.link.client.socket.write(bad)
        bus.link.client.socket.flush()
        time.sleep(0.05)
        assert all(bus.read(bus.slave(j), "mode") == MODE_OFF for j in range(3))
        assert sorted(bus.missed_quick_stop()) == [0, 1, 2]


def test_twin_backlash_makes_the_encoder_lag_on_reversal():
    from drivers.sc040b import MODE_POSITION_RAMP, REGISTERS, to_words
    from drivers.sim.twin import MechanismTwin
    from planner.geometry import load_geometry

    g = load_geometry()
    twin = MechanismTwin(g, DEVICE, g.q_home.copy(), backlash_rad=math.radians(0.5))
    twin.write_register(0, REGISTERS["mode"].number, [MODE_POSITION_RAMP])

    def go(delta_deg):
        target = twin._joint_to_counts(0, g.q_home[0] + math.radians(delta_deg))
        twin.write_register(0, REGISTERS["target"].number, to_words(target, REGISTERS["target"]))
        for _ in range(3000):
            twin.step(0.001)

    go(2.0)
    lag_forward = twin.q[0] - twin.encoder_angles()[0]
    go(1.0)
    lag_back = twin.q[0] - twin.encoder_angles()[0]
    # (the servo loop's integral overshoots by a few thousandths of a degree and comes back)
    assert math.isclose(lag_forward, math.radians(0.25), abs_tol=math.radians(0.01))  # slack taken up one way
    assert math.isclose(lag_back, -math.radians(0.25), abs_tol=math.radians(0.01))  # and the other way on reversal


def test_a_failing_control_cycle_quick_stops_every_drive_and_faults(sim):
    """A control cycle that raises (a bug, or a bus failure it did not handle: the short
    answer above crashed the motor service) must not end the service with the drives on
    their last command: the node logs it, quick-stops every drive and faults."""
    import io

    import zenoh

    from drivers.sc040b import MODE_QUICK_STOP
    from motion.compile import Drives
    from motion.model import Motion
    from services.config import load_config
    from services.log import EventLog
    from services.motor_controller import MotorController, State
    from services.motor_service import MotorNode

    ports, _ = sim
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    bus = MotorBus(ports["modbus"], DEVICE.motors, JointFrame.of((0, 0, 0), (-3, -3, -3), (3, 3, 3)))
    out = io.StringIO()
    node = None
    try:
        bus.connect()
        ctl = MotorController(
            Drives(bus.limits, DEVICE.motors.gear_ratio, Motion.of(DEVICE), None), lambda wp: None, 0.12, time.monotonic
        )
        node = MotorNode(
            load_config(), session, bus, ctl, EventLog("motor", out), DEVICE.motors.gear_ratio, np.zeros(3)
        )
        try:
            raise IndexError("list index out of range")
        except IndexError as exc:
            node.internal_error(exc)
        assert ctl.state == State.FAULT and ctl.last_error.code == "INTERNAL"
        assert all(bus.read(bus.slave(j), "mode") == MODE_QUICK_STOP for j in range(3))
        events = [json.loads(line) for line in out.getvalue().splitlines()]
        assert any(e["event"] == "internal_error" and "IndexError" in e["error"] for e in events), events
    finally:
        if node is not None:
            node.close()
        bus.close()
        session.close()


@contextlib.contextmanager
def _motor_node(sim, watchdog_s: float = 0.12):
    """A MotorNode on the simulated device's drives and a loopback peer session: its stop
    thread running, its control thread the caller's."""
    import io

    import zenoh

    from motion.compile import Drives
    from motion.model import Motion
    from services.config import load_config
    from services.log import EventLog
    from services.motor_controller import MotorController
    from services.motor_service import MotorNode

    ports, _ = sim
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    bus = MotorBus(ports["modbus"], DEVICE.motors, JointFrame.of((0, 0, 0), (-3, -3, -3), (3, 3, 3)))
    node = None
    try:
        bus.connect()
        drives = Drives(bus.limits, DEVICE.motors.gear_ratio, Motion.of(DEVICE), None)
        ctl = MotorController(drives, lambda wp, radii=None: None, watchdog_s, time.monotonic)
        node = MotorNode(
            load_config(), session, bus, ctl, EventLog("motor", io.StringIO()), DEVICE.motors.gear_ratio, np.zeros(3)
        )
        yield node, ctl, bus
    finally:
        if node is not None:
            node.close()
        bus.close()
        session.close()


def test_a_target_refused_after_the_watchdogs_stop_leaves_stale_data_the_cause(sim):
    """The watchdog quick-stops the drives (stale encoder data) while the control thread
    writes a target, which the bus refuses (STOP_LATCHED): the watchdog's stop is the cause,
    so the fault says STALE_STATE (a reset then says why it stopped)."""
    from drivers.bus_ops import Write
    from schemas.messages import StateCommand
    from services.motor_controller import State

    with _motor_node(sim) as (node, ctl, _):
        ctl.on_encoders(np.zeros(3), time.monotonic())
        node.apply(ctl.handle(StateCommand(command="enable")))
        assert ctl.state == State.ENABLED, ctl.last_error
        node.stops.watchdog_stop()  # the stop thread's: the quick stop, its verdict left for the control thread
        node.apply([Write("move_to", 0, (0.0,))])  # the control thread's target, refused by the latch
        assert ctl.state == State.FAULT and ctl.last_error.code == "STALE_STATE", ctl.last_error


def _stop_by(source: str, node) -> None:
    """One stop source as the motor service makes it: an e-stop's verdict put by its callback
    and its quick stop by the stop thread; the watchdog's; the move monitor's."""
    from schemas.messages import Estop

    if source == "estop":
        node.arbiter.put(Estop(reason="race"))
        node.stops.quick_stop_now()
    elif source == "watchdog":
        node.stops.watchdog_stop()
    else:
        node.stops.monitor_stop("race: off the curve", "TUBE_EXCEEDED", 0.01)


CAUSE = {"estop": "ESTOP", "watchdog": "STALE_STATE", "monitor": "TUBE_EXCEEDED"}


def _race_stops(sim, sources: tuple[str, ...], trials: int, target: bool) -> None:
    """Each trial: the drives enabled, then the sources' stops (and, with `target`, a target
    from the control thread, which a stop's latch refuses) released together at a barrier,
    then the control cycle's take. The cause is the first source in the arbiter's order, and
    no thread but the control thread writes the controller (ctl.own: a write from another
    raises)."""
    from drivers.bus_ops import Write
    from schemas.messages import StateCommand
    from services.motor_controller import State

    with _motor_node(sim, watchdog_s=5.0) as (node, ctl, _):
        ctl.own()
        for trial in range(trials):
            ctl.on_encoders(np.zeros(3), time.monotonic())
            node.step(StateCommand(command="enable"))
            assert ctl.state == State.ENABLED, (trial, ctl.last_error)
            barrier, errors = threading.Barrier(len(sources) + 1), []  # (the control thread waits too)

            def stop(source: str, barrier=barrier, errors=errors) -> None:
                try:
                    barrier.wait(timeout=5)
                    _stop_by(source, node)
                except BaseException as exc:  # noqa: BLE001 - reported below
                    errors.append(exc)

            threads = [threading.Thread(target=stop, args=(src,)) for src in sources]
            for t in threads:
                t.start()
            barrier.wait(timeout=5)
            if target:
                node.apply([Write("move_to", 0, (0.0,))])  # refused if a quick stop latched first
            for t in threads:
                t.join(timeout=5)
            assert not errors and not any(t.is_alive() for t in threads), errors
            node.take_stops()  # the control cycle's
            assert ctl.state == State.FAULT and ctl.last_error.code == CAUSE[sources[0]], (trial, ctl.last_error)
            assert not node.arbiter.pending()


@pytest.mark.parametrize("source", list(CAUSE))
def test_a_stop_raced_against_a_target_is_the_cause(sim, source):
    """A target the stop's latch refused takes the stop's verdict (made under the arbiter's
    lock with its quick stop), so the refusal never becomes the cause."""
    _race_stops(sim, (source,), trials=40, target=True)


@pytest.mark.parametrize("pair", [("estop", "watchdog"), ("estop", "monitor"), ("watchdog", "monitor")])
def test_two_stops_raced_leave_the_first_in_the_arbiters_order_the_cause(sim, pair):
    """Two stops made at once, whichever quick stop came first: the cause is the arbiter's first."""
    _race_stops(sim, pair, trials=30, target=False)


class StaleFiveSlave(LateSlave):
    """Drives whose mode reads 21 (position with ramp) and whose status reads 5: the first
    request is answered `late_s` after it came, the others `delay_s` after; writes are answered and
    recorded (slave id, first value); broadcasts get no answer."""

    def __init__(self, late_s: float, delay_s: float) -> None:
        self.writes: list[tuple[int, int]] = []
        super().__init__(late_s, delay_s)

    def _answer(self, request: bytes) -> bytes | None:
        from pymodbus.framer import FramerRTU

        if request[1] in (6, 16):
            if request[0] == 0:
                return None
            if request[1] == 6:
                self.writes.append((request[0], int.from_bytes(request[4:6], "big")))
                return request  # a single write's answer echoes it
            self.writes.append((request[0], int.from_bytes(request[7:9], "big")))
            body = request[:6]  # a multiple write's: id, function, address, count
            return body + FramerRTU.compute_CRC(body).to_bytes(2, "big")
        address = int.from_bytes(request[2:4], "big")
        return self._read_answer(request, 21 if address == REGISTERS["mode"].address else 5)


def test_an_estop_read_back_never_takes_a_late_answer_for_a_stopped_drive():
    """A status read times out and its answer (5) comes late, just as an e-stop's read-back
    asks drive 1 for its mode (21): the late 5 must not pass for 'in quick stop'. Every
    drive is told quick stop on its own (on the old code drive 1 was not)."""
    from dataclasses import replace

    cfg = replace(DEVICE.motors, timeout_s=0.1, retries=0, broadcast_quick_stop=True)
    line = StaleFiveSlave(late_s=0.105, delay_s=0.02)  # the late 5 comes before the read-back's own 21
    bus = MotorBus(line.path, cfg, JointFrame.of((0, 0, 0), (-1, -1, -1), (1, 1, 1)))
    try:
        with bus:
            with pytest.raises(MotorFault):
                bus.read(bus.slave(0), "status")  # its answer is on its way
            assert bus.quick_stop_all() == []
            told = {slave for slave, value in line.writes if value == MODE_QUICK_STOP}
            assert told == set(cfg.slave_ids), line.writes
    finally:
        line.close()


@pytest.mark.timeout(60)
@pytest.mark.parametrize(
    ("env", "drop_root", "expected"),
    [({}, False, "fifo"), ({"QSPM_REALTIME": "0"}, False, "other"), ({}, True, "other")],
)
def test_real_time_scheduling_is_best_effort(env, drop_root, expected):
    """drivers.realtime in a process of its own: SCHED_FIFO at the listed priority where
    allowed (root here), the ordinary policy when turned off or without the privilege (then
    it says why), and nothing for a process it does not list."""
    import json
    import os
    import subprocess
    import sys

    if os.geteuid() != 0:
        pytest.skip("needs root to show both outcomes")
    code = (
        "import json, os\n"
        + ("os.setuid(65534)\n" if drop_root else "")
        + "from drivers.realtime import make_realtime, raise_priority\n"
        "got = make_realtime('motor'); other = make_realtime('planner')\n"
        "fifo = os.sched_getscheduler(0) == os.SCHED_FIFO\n"
        "print(json.dumps([got, other, fifo, raise_priority('motor'), raise_priority('planner')]))\n"
    )
    run_env = {k: v for k, v in os.environ.items() if k != "QSPM_REALTIME"} | env
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=30,
        env=run_env,
        cwd=str(REPO),
    )
    got, other, is_fifo, raised, unlisted = json.loads(out.stdout)
    assert got["policy"] == expected and is_fifo == (expected == "fifo"), out
    assert other == {"policy": "other"}
    assert unlisted == {}  # a process on neither list: nothing to say
    if expected == "fifo":
        assert got["priority"] == 50 and got["switch_interval_ms"] == 1.0
        assert raised == got
    else:
        assert got["wanted"] == 50 and got["why"]
        # the nice fallback: had as root, refused (and said) without the privilege
        assert raised["nice"] == (0 if drop_root else -10) and ("error" in raised) == drop_root, raised


def test_garbage_collections_are_frozen_out_and_long_ones_logged():
    """drivers.realtime: after freeze_heap() a full collection no longer walks the frozen
    objects, and log_gc_pauses reports each collection longer than its threshold (0 here:
    every one) with its generation."""
    import gc

    from drivers.realtime import freeze_heap, log_gc_pauses

    events: list[tuple[str, dict]] = []
    before = list(gc.callbacks)
    try:
        frozen = freeze_heap()
        assert frozen > 10_000 and gc.get_freeze_count() == frozen
        log_gc_pauses(lambda event, **kw: events.append((event, kw)), threshold_ms=0.0)
        gc.collect()
        assert events and events[-1][0] == "gc_pause" and events[-1][1]["generation"] == 2
        assert events[-1][1]["ms"] >= 0
    finally:
        gc.callbacks[:] = before
        gc.unfreeze()
