"""Simplex Motion SC-series drives over Modbus RTU (pymodbus): the register map and the bus.

Register numbers are the vendor manual's (1-based); pymodbus addresses are one less. Every
write is range-checked here, before it leaves the process; reads and (idempotent,
absolute-value) writes are retried; a drive that stops answering is a fault.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from dataclasses import dataclass

from drivers.config import MotorConfig


@dataclass(frozen=True)
class Register:
    number: int  # 1-based, as in the manual
    words: int  # 1 or 2 (int32, high word first)
    signed: bool
    note: str

    @property
    def address(self) -> int:
        return self.number - 1


# The one register table (docs/deployment.md prints it).
REGISTERS: dict[str, Register] = {
    "position": Register(200, 2, True, "motor position, counts (int32, high word first)"),
    "speed": Register(202, 1, True, "raw * 16 * 360 / 4096 = deg/s, motor side"),
    "torque": Register(203, 1, True, "mNm"),
    "torque_max": Register(204, 1, False, "mNm"),
    "options": Register(212, 1, False, "bits 12-15 select 4096 / 8192 / 16384 counts per rev"),
    "ramp_speed_max": Register(351, 1, False, "same scale as speed"),
    "ramp_accel_max": Register(353, 1, False, "raw * 256 * 360 / 4096 = deg/s^2, motor side"),
    "ramp_decel_max": Register(354, 1, False, "same scale as ramp_accel_max"),
    "mode": Register(400, 1, False, "0 off, 1 reset, 5 quick stop, 20 position, 21 position with ramp, 40 torque"),
    "status": Register(410, 1, False, "drive status bits"),
    "error": Register(415, 1, False, "drive error code"),
    "target": Register(450, 2, True, "int32 target; torque: +-32767 = +-full torque"),
    "target_select": Register(452, 1, False, "0 = target from the register"),
}

MODE_OFF, MODE_RESET, MODE_QUICK_STOP, MODE_POSITION, MODE_POSITION_RAMP, MODE_TORQUE = 0, 1, 5, 20, 21, 40
MODES = {MODE_OFF, MODE_RESET, MODE_QUICK_STOP, MODE_POSITION, MODE_POSITION_RAMP, MODE_TORQUE}
MOTION_MODES = {MODE_POSITION, MODE_POSITION_RAMP, MODE_TORQUE}
CONFIRMED_STOP_S = 0.2  # a quick stop asked again this soon after a confirmed one, still latched, is not rewritten
STATUS_TARGET_REACHED = 1 << 0
STATUS_MOVING = 1 << 1
SPEED_SCALE = 16 * 360 / 4096  # deg/s per raw unit
ACCEL_SCALE = 256 * 360 / 4096  # deg/s^2 per raw unit


def to_words(value: int, reg: Register) -> list[int]:
    """A value as the register's 16-bit words (two's complement, high word first)."""
    bits = 16 * reg.words
    lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if reg.signed else (0, (1 << bits) - 1)
    if not lo <= value <= hi:
        raise ValueError(f"{value} does not fit register {reg.number}")
    v = value & ((1 << bits) - 1)
    return [(v >> 16) & 0xFFFF, v & 0xFFFF] if reg.words == 2 else [v]


def from_words(words: list[int], reg: Register) -> int:
    v = (words[0] << 16) | words[1] if reg.words == 2 else words[0]
    bits = 16 * reg.words
    if reg.signed and v >= 1 << (bits - 1):
        v -= 1 << bits
    return v


class MotorError(RuntimeError):
    """A refused command (never sent) or a failed exchange."""

    def __init__(self, code: str, message: str, slave: int | None = None) -> None:
        super().__init__(message)
        self.code = code
        self.slave = slave


class MotorFault(MotorError):
    """A drive that stopped answering: the bus must not be trusted for motion."""


@dataclass(frozen=True)
class Limits:
    """Raw register values for the Table A3 limits, and what they mean at the joint."""

    ramp_speed_raw: int
    ramp_accel_raw: int
    torque_max_mNm: int

    def joint_speed(self, gear_ratio: float) -> float:
        return math.radians(self.ramp_speed_raw * SPEED_SCALE) / gear_ratio

    def joint_accel(self, gear_ratio: float) -> float:
        return math.radians(self.ramp_accel_raw * ACCEL_SCALE) / gear_ratio


def table_a3_limits(cfg: MotorConfig) -> Limits:
    """Table A3 driver limits as raw values, rounded down so they are never exceeded."""
    speed = int(math.floor(cfg.speed_max_rpm * 6.0 / SPEED_SCALE))  # rpm -> deg/s is * 6
    accel = int(math.floor(cfg.accel_max_rpm_s * 6.0 / ACCEL_SCALE))
    return Limits(speed, accel, int(cfg.torque_max_mNm))


@dataclass(frozen=True)
class JointFrame:
    """Where the joints sit on the motor shafts: the angle at zero counts (home) and the range
    a target may take (the geometry's joint box), rad per joint."""

    home: tuple[float, float, float]
    lower: tuple[float, float, float]
    upper: tuple[float, float, float]

    @classmethod
    def of(cls, home, lower, upper) -> JointFrame:
        t = lambda v: tuple(float(x) for x in v)  # noqa: E731
        return cls(t(home), t(lower), t(upper))


def _rtu_client(port: str, cfg: MotorConfig):
    """Modbus RTU on a serial device, or RTU frames over TCP for `socket://host:port` (a
    serial-to-Ethernet bridge, or the simulated device in another container)."""
    if port.startswith("socket://"):
        from pymodbus import FramerType
        from pymodbus.client import ModbusTcpClient

        host, _, tcp_port = port.removeprefix("socket://").rpartition(":")
        if not host or not tcp_port.isdigit():
            raise MotorFault("NO_BUS", f"bad Modbus URL {port!r}: use socket://HOST:PORT")
        return ModbusTcpClient(host, port=int(tcp_port), framer=FramerType.RTU, timeout=cfg.timeout_s, retries=0)
    from pymodbus.client import ModbusSerialClient

    return ModbusSerialClient(
        port,
        baudrate=cfg.baudrate,
        parity=cfg.parity,
        bytesize=cfg.bytesize,
        stopbits=cfg.stopbits,
        timeout=cfg.timeout_s,
        retries=0,  # retried here, where we know what is safe
    )


class MotorBus:
    """Three SC040B drives on one Modbus RTU line, in joint units (rad, rad/s, N m).

    The bus owns its limits (Table A3 ramps and torque from the device file, the joint range
    from `frame`) and checks every write against them in one place, `_check`, before it is
    sent. The target register means counts in position modes and torque in torque mode, so
    the bus tracks the mode it set on each drive."""

    def __init__(self, port: str, cfg: MotorConfig, frame: JointFrame) -> None:
        self.cfg = cfg
        self.limits = table_a3_limits(cfg)
        self.frame = frame
        self.home = frame.home
        self._mode: dict[int, int] = {}  # slave -> the mode this bus last set
        self.port = port
        self.client = _rtu_client(port, cfg)
        self._line = threading.Lock()
        # An e-stop's exchanges go first: Python's locks are not fair, and a control loop that
        # releases and re-takes the line between exchanges could keep an e-stop waiting for many.
        self._gate = threading.Condition()
        self._urgent_owner: int | None = None  # the thread whose exchanges go first
        self._line_dirty = False  # an answer was missed: a late one may still be on its way
        self._counts_per_rad = cfg.counts_per_rev * cfg.gear_ratio / (2 * math.pi)
        self._torque_raw_max = int(self.limits.torque_max_mNm / cfg.full_torque_mNm * 32767)
        self._joint_of = {sid: j for j, sid in enumerate(cfg.slave_ids)}
        self.last_quick_stop: dict = {}  # how the last quick_stop_all went: broadcast_ts (all took it), retold
        # The stop latch: after a quick stop, no target or motion mode is written until the
        # controller has taken the stop in and is enabled again on purpose (clear_stops).
        self.stops = 0
        self._stops_cleared = 0
        self._confirmed_at = -math.inf  # when every drive last took a quick stop
        self._line_taken: float | None = None  # when the last broadcast quick stop had the line

    # ----- lifecycle -----------------------------------------------------------------
    def connect(self) -> None:
        if not self.client.connect():
            raise MotorFault("NO_BUS", f"cannot open the Modbus port {self.port}")

    def close(self) -> None:
        self.client.close()

    def __enter__(self) -> MotorBus:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ----- raw exchange ----------------------------------------------------------------
    def _exchange(self, slave: int, what: str, fn, words: int | None = None):
        """One request and its answer, retried; one at a time on the line (the lock lets an
        e-stop from another thread in between two exchanges of the control loop).

        RTU answers carry no transaction id: an answer that comes after its request's
        timeout would be read as the next request's (seen under load: a one-register answer
        taken for a four-register read, which crashed the motor service). So after a missed
        or malformed answer the line is drained for one timeout before the next request
        (`_drain`), and a read's answer must hold the `words` registers asked for."""
        last = None
        for _ in range(self.cfg.retries + 1):
            self._wait_for_urgent()
            if self._line_dirty and self._urgent_owner != threading.get_ident():
                self._drain()  # (an e-stop's exchanges do not wait: their writes are re-checked)
            try:
                with self._line:
                    rr = fn()
            except Exception as exc:  # pymodbus raises ModbusIOException & co. on timeouts
                last = f"{type(exc).__name__}: {exc}"
                self._line_dirty = True
                continue
            if rr.isError():
                raise MotorError("MODBUS_EXCEPTION", f"slave {slave} refused {what}: {rr}", slave)
            got = len(getattr(rr, "registers", ()))
            if words is not None and got != words:
                last = f"answer with {got} registers, {words} asked"
                self._line_dirty = True
                continue
            return rr
        raise MotorFault("NO_ANSWER", f"slave {slave} did not answer {what} ({last})", slave)

    def _drain(self) -> None:
        """Wait one answer timeout, then discard whatever the line delivered meanwhile: a
        late answer to a request already given up on. The line lock is not held while
        waiting (an e-stop may use the line)."""
        time.sleep(self.cfg.timeout_s)
        with self._line:
            self._line_dirty = False
            sock = getattr(self.client, "socket", None)
            if sock is None:
                return
            if hasattr(sock, "reset_input_buffer"):  # pyserial
                with contextlib.suppress(Exception):
                    sock.reset_input_buffer()
                return
            previous = sock.gettimeout()  # a TCP bridge: read until nothing is waiting
            try:
                sock.settimeout(0.0)
                for _ in range(1024):  # bounded: at most 4 MB of stale bytes
                    if not sock.recv(4096):
                        break
            except OSError:
                pass
            finally:
                with contextlib.suppress(OSError):
                    sock.settimeout(previous)

    def _await_turn(self, me: int) -> None:
        """With the gate held: wait while another thread's e-stop exchanges are in progress."""
        while self._urgent_owner is not None and self._urgent_owner != me:
            self._gate.wait(0.05)

    def _wait_for_urgent(self) -> None:
        with self._gate:
            self._await_turn(threading.get_ident())

    @contextlib.contextmanager
    def _urgent(self):
        """This thread's exchanges go first until the block ends (re-entrant in one thread)."""
        me = threading.get_ident()
        with self._gate:
            nested = self._urgent_owner == me
            self._await_turn(me)
            self._urgent_owner = me
        try:
            yield
        finally:
            if not nested:
                with self._gate:
                    self._urgent_owner = None
                    self._gate.notify_all()

    def read(self, slave: int, name: str) -> int:
        reg = REGISTERS[name]
        rr = self._exchange(
            slave,
            f"read {name}",
            lambda: self.client.read_holding_registers(reg.address, count=reg.words, device_id=slave),
            words=reg.words,
        )
        return from_words(list(rr.registers), reg)

    def read_block(self, slave: int, first: str, count: int) -> list[int]:
        reg = REGISTERS[first]
        rr = self._exchange(
            slave,
            f"read {count} from {first}",
            lambda: self.client.read_holding_registers(reg.address, count=count, device_id=slave),
            words=count,
        )
        return list(rr.registers)

    def write(self, slave: int, name: str, value: int) -> None:
        """Write one register after the checks (absolute values: safe to retry)."""
        self._check(slave, name, value)
        reg = REGISTERS[name]
        words = to_words(int(value), reg)
        self._exchange(slave, f"write {name}={value}", lambda: self.client.write_registers(reg.address, words, device_id=slave))
        if name == "mode":
            self._mode[slave] = int(value)

    def write_run(self, slave: int, values: dict[str, int]) -> None:
        """Write registers that follow each other in the map in one exchange, each checked
        first like `write` (one Modbus frame instead of several: a via point's ramp change)."""
        regs = sorted(((REGISTERS[n], n, v) for n, v in values.items()), key=lambda t: t[0].number)
        for (a, _, _), (b, _, _) in zip(regs, regs[1:]):
            if b.number != a.number + a.words:
                raise MotorError("NOT_WRITABLE", f"registers {a.number} and {b.number} are not contiguous", slave)
        for _, name, value in regs:
            self._check(slave, name, value)
        words = [w for reg, _, value in regs for w in to_words(int(value), reg)]
        first = regs[0][0]
        what = ", ".join(f"{n}={v}" for _, n, v in regs)
        self._exchange(slave, f"write {what}", lambda: self.client.write_registers(first.address, words, device_id=slave))

    def _check(self, slave: int, name: str, value: int) -> None:
        """The one place every write is judged: writable register, integer, within the limits,
        and no motion while the stop latch is set."""
        if self.stops > self._stops_cleared and (name == "target" or (name == "mode" and value in MOTION_MODES)):
            raise MotorFault("STOP_LATCHED", f"{name}={value} refused: quick-stopped and not enabled since", slave)
        if not isinstance(value, int) or isinstance(value, bool):
            raise MotorError("OUT_OF_RANGE", f"{name} must be an integer, got {value!r}", slave)
        if slave not in self._joint_of:
            raise MotorError("OUT_OF_RANGE", f"slave {slave} is not one of this bus's drives {self.cfg.slave_ids}", slave)
        lim = self.limits
        if name == "target":
            bad, what = self._target_out_of_range(slave, value)
        else:
            bad = {
                "mode": value not in MODES,
                "ramp_speed_max": not 0 < value <= lim.ramp_speed_raw,
                "ramp_accel_max": not 0 < value <= lim.ramp_accel_raw,
                "ramp_decel_max": not 0 < value <= lim.ramp_accel_raw,
                "torque_max": not 0 < value <= lim.torque_max_mNm,
                "target_select": value != 0,
            }.get(name)
            what = "the Table A3 limits"
        if bad is None:
            raise MotorError("NOT_WRITABLE", f"register {name} is not written by this driver", slave)
        if bad:
            raise MotorError("OUT_OF_RANGE", f"{name}={value} is outside {what}", slave)

    def _target_out_of_range(self, slave: int, value: int) -> tuple[bool, str]:
        """Torque mode: |target| within the torque limit; any other mode: counts within the
        joint range (so a target written before a mode change is safe in both readings)."""
        if self._mode.get(slave) == MODE_TORQUE:
            return abs(value) > self._torque_raw_max, f"the {self.limits.torque_max_mNm} mNm torque limit"
        j = self._joint_of[slave]
        lo, hi = sorted((self.joint_to_counts(j, self.frame.lower[j]), self.joint_to_counts(j, self.frame.upper[j])))
        return not lo <= value <= hi, f"joint {j}'s range [{lo}, {hi}] counts"

    # ----- joint-level API -------------------------------------------------------------
    def slave(self, joint: int) -> int:
        if joint not in (0, 1, 2):
            raise MotorError("OUT_OF_RANGE", f"joint index must be 0, 1 or 2, got {joint}")
        return self.cfg.slave_ids[joint]

    def joint_to_counts(self, joint: int, angle: float) -> int:
        return int(round((angle - self.home[joint]) * self._counts_per_rad))

    def counts_to_joint(self, joint: int, counts: int) -> float:
        return self.home[joint] + counts / self._counts_per_rad

    def configure(self, joint: int) -> None:
        """Table A3 ramp and torque limits, target from the register."""
        s = self.slave(joint)
        self.write(s, "target_select", 0)
        self.write(s, "ramp_speed_max", self.limits.ramp_speed_raw)
        self.write(s, "ramp_accel_max", self.limits.ramp_accel_raw)
        self.write(s, "ramp_decel_max", self.limits.ramp_accel_raw)
        self.write(s, "torque_max", self.limits.torque_max_mNm)

    def set_mode(self, joint: int, mode: int) -> None:
        self.write(self.slave(joint), "mode", mode)

    def enable_position(self, joint: int) -> None:
        """Position mode with the drive's ramp (the drive holds where it is until a target)."""
        self.set_mode(joint, MODE_POSITION_RAMP)

    def enable_torque(self, joint: int) -> None:
        """Torque mode with a zero target first, so enabling never jerks the joint. The drive
        is switched off first: in a position mode a zero target would mean "go home"."""
        self.set_mode(joint, MODE_OFF)
        self.write(self.slave(joint), "target", 0)
        self.set_mode(joint, MODE_TORQUE)

    def disable(self, joint: int) -> None:
        self.set_mode(joint, MODE_OFF)

    def quick_stop(self, joint: int) -> None:
        """Brake to rest at the drive's quick-stop deceleration."""
        self.set_mode(joint, MODE_QUICK_STOP)

    def quick_stop_all(self) -> list[MotorError]:
        """Quick stop on every drive, continuing past failures (returned), for e-stops.

        With `broadcast_quick_stop`, one broadcast frame tells every drive at once (about a
        millisecond on the line instead of three exchanges), then each drive is read back and
        told again on its own if it is not in quick stop: the broadcast is the fast path, the
        per-drive writes stay the guarantee."""
        if self.still_stopped():  # an e-stop is handled by the e-stop thread, then by the controller
            self.last_quick_stop = {"broadcast_ts": None, "retold": 0, "already_stopped": True}
            return []
        self.stops += 1  # latched before the first frame: nothing written after it may undo it
        called = time.time()
        with self._urgent():
            if self.cfg.broadcast_quick_stop:
                told = self.broadcast_quick_stop()
                missed = self.missed_quick_stop()
                # (where an e-stop's time went: the call, the line free of the exchange in flight)
                self.last_quick_stop = {"broadcast_ts": None if missed else told, "retold": len(missed),
                                        "called_ts": called, "line_ts": self._line_taken}  # fmt: skip
                failures = self._each_quick_stop(missed)
            else:
                self.last_quick_stop = {"broadcast_ts": None, "retold": 3}
                failures = self._each_quick_stop(range(3))
            if not failures:
                self._confirmed_at = time.monotonic()
            return failures

    def still_stopped(self) -> bool:
        """Latched since a quick stop every drive confirmed a moment ago: no motion write can
        have been sent since, so the drives are still stopped and need not be told again."""
        return self.stops > self._stops_cleared and time.monotonic() - self._confirmed_at < CONFIRMED_STOP_S

    def clear_stops(self) -> None:
        """The controller enables again after a stop it has handled: motion writes are allowed."""
        self._stops_cleared = self.stops

    def broadcast_quick_stop(self) -> float | None:
        """Mode 5 to Modbus id 0: every drive on the line, no answer (none may answer a
        broadcast). Returns when it was sent (wall clock, the logs' clock), None if it was not."""
        from pymodbus.framer import FramerRTU

        reg = REGISTERS["mode"]
        pdu = bytes([0, 6]) + reg.address.to_bytes(2, "big") + MODE_QUICK_STOP.to_bytes(2, "big")
        frame = pdu + FramerRTU.compute_CRC(pdu).to_bytes(2, "big")
        # Written as raw bytes: pymodbus's client waits out its timeout for the answer a
        # broadcast never gets (no_response_expected notwithstanding, 3.16).
        with self._line:
            self._line_taken = time.time()
            try:
                line = self.client.socket
                if hasattr(line, "sendall"):  # RTU over TCP
                    line.sendall(frame)
                else:
                    line.write(frame)
                    line.flush()
            except Exception:  # noqa: BLE001 - the per-drive read-back is the guarantee
                return None
            told = time.time()
            time.sleep(3.5 * 11 / self.cfg.baudrate)  # the RTU silent interval before the next frame
        for slave in self.cfg.slave_ids:
            self._mode[slave] = MODE_QUICK_STOP
        return told

    def missed_quick_stop(self) -> list[int]:
        """The joints whose drive does not read back quick stop (or does not answer). On a
        line that has just missed an answer (`_line_dirty`: the e-stop does not wait for the
        drain) the late answer may still come, and RTU answers carry no id: a stale one-register
        answer reading 5 would pass for a drive in quick stop. So from there on every drive
        counts as missed and is told on its own."""
        missed = []
        for joint in range(3):
            if self._line_dirty:
                missed.append(joint)
                continue
            try:
                if self.read(self.slave(joint), "mode") != MODE_QUICK_STOP:
                    missed.append(joint)
            except MotorError:
                missed.append(joint)
        return missed

    def _each_quick_stop(self, joints) -> list[MotorError]:
        failures = []
        for joint in joints:
            try:
                self.quick_stop(joint)
            except MotorError as exc:
                failures.append(exc)
        return failures

    def move_to(self, joint: int, angle: float) -> None:
        """Position target; refused (never sent) outside the bus's joint range."""
        if not math.isfinite(angle):
            raise MotorError("OUT_OF_RANGE", f"joint {joint} target is not finite")
        if not self.frame.lower[joint] <= angle <= self.frame.upper[joint]:
            raise MotorError("OUT_OF_RANGE", f"joint {joint} target {math.degrees(angle):.3f} deg is outside the joint range")
        self.write(self.slave(joint), "target", self.joint_to_counts(joint, angle))

    def set_torque(self, joint: int, torque_nm: float) -> None:
        """Torque-mode target at the joint, refused beyond the Table A3 torque limit."""
        motor_mnm = torque_nm / self.cfg.gear_ratio * 1000.0
        if not math.isfinite(motor_mnm) or abs(motor_mnm) > self.limits.torque_max_mNm:
            raise MotorError(
                "OUT_OF_RANGE", f"joint {joint} torque {torque_nm:.4f} N m exceeds the {self.limits.torque_max_mNm} mNm limit"
            )
        if self._mode.get(self.slave(joint)) != MODE_TORQUE:
            raise MotorError("INVALID_STATE", f"joint {joint} is not in torque mode")
        raw = int(round(motor_mnm / self.cfg.full_torque_mNm * 32767))
        self.write(self.slave(joint), "target", raw)

    def motion(self, joint: int) -> dict:
        """Joint position (rad), velocity (rad/s) and motor torque (mNm): one exchange (the
        contiguous registers 200-203), what the 20 Hz measured feed needs."""
        w = self.read_block(self.slave(joint), "position", 4)  # 200-203: position (2), speed, torque
        pos = from_words(w[0:2], REGISTERS["position"])
        speed = from_words(w[2:3], REGISTERS["speed"])
        torque = from_words(w[3:4], REGISTERS["torque"])
        return {
            "position": self.counts_to_joint(joint, pos),
            "velocity": math.radians(speed * SPEED_SCALE) / self.cfg.gear_ratio,
            "torque_mNm": torque,
        }

    def state(self, joint: int) -> dict:
        """motion() and the drive's mode, status and error: four exchanges (the three registers
        are far apart, and a drive need not answer for the ones between)."""
        s = self.slave(joint)
        return {**self.motion(joint), "mode": self.read(s, "mode"), "status": self.read(s, "status"),
                "error": self.read(s, "error")}  # fmt: skip

    def timed_read(self, joint: int) -> float:
        """One register round trip in seconds (for probes)."""
        t = time.perf_counter()
        self.read(self.slave(joint), "status")
        return time.perf_counter() - t


def ramp_limits(speed_raw: int, accel_raw: int, decel_raw: int, gear_ratio: float) -> tuple[float, float, float]:
    """Joint-side (speed rad/s, accel rad/s^2, decel rad/s^2) of raw ramp register values."""
    v = math.radians(speed_raw * SPEED_SCALE) / gear_ratio
    return v, math.radians(accel_raw * ACCEL_SCALE) / gear_ratio, math.radians(decel_raw * ACCEL_SCALE) / gear_ratio


def ramp_step(q: float, v: float, goal: float, v_max: float, a_max: float, dec: float, dt: float) -> tuple[float, float]:
    """One time step of the drive's online trapezoid (position-with-ramp mode): never faster
    than what still stops at the goal, speed and acceleration limited. The one model of the
    drive: the simulated device moves by it, the motor service predicts its curves by it."""
    dist = goal - q
    v_des = math.copysign(min(v_max, math.sqrt(2 * dec * abs(dist))), dist)
    speeding_up = abs(v_des) > abs(v) and v_des * v >= 0
    limit = (a_max if speeding_up else dec) * dt
    v += max(-limit, min(limit, v_des - v))
    nxt = q + v * dt
    if abs(dist) < 1e-9 or (goal - nxt) * dist <= 0:  # arrived, or would cross
        return goal, 0.0
    return nxt, v


def trapezoid_time(distance: float, v_max: float, a_max: float) -> float:
    """Time of a rest-to-rest move with a trapezoidal (or triangular) speed profile."""
    d = abs(distance)
    if d == 0:
        return 0.0
    if d >= v_max * v_max / a_max:
        return d / v_max + v_max / a_max
    return 2 * math.sqrt(d / a_max)
