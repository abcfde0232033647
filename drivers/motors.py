"""The three drives at the joints: a joint-level interface over one Modbus line.

Every write is judged here, in one place (`MotorBus._check`), before it leaves the process:
a writable register of the map (sc040b.py), an integer within the device's Table A3 limits
and the joint range, and no motion while the stop latch is set. Quick stops (broadcast, then
read back and told again drive by drive) are the e-stop's path. The line itself is
modbus_link.py's; what the drive does with a target is drive_model.py's.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

from drivers.bus_ops import BusFailure, BusOp, QuickStopReport, Write
from drivers.config import MotorConfig
from drivers.modbus_link import ModbusLink, MotorError, MotorFault
from drivers.sc040b import (
    MODE_OFF,
    MODE_POSITION_RAMP,
    MODE_QUICK_STOP,
    MODE_TORQUE,
    MODES,
    MOTION_MODES,
    REGISTERS,
    SPEED_SCALE,
    from_words,
    table_a3_limits,
    to_words,
)

__all__ = ["CONFIRMED_STOP_S", "JointFrame", "MotorBus", "MotorError", "MotorFault"]

CONFIRMED_STOP_S = 0.2  # a quick stop asked again this soon after a confirmed one, still latched, is not rewritten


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


class MotorBus:
    """Three SC040B drives on one Modbus line (a ModbusLink), in joint units (rad, rad/s, N m).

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
        self.link = ModbusLink(port, cfg)
        self._counts_per_rad = cfg.counts_per_rev * cfg.gear_ratio / (2 * math.pi)
        self._torque_raw_max = int(self.limits.torque_max_mNm / cfg.full_torque_mNm * 32767)
        self._joint_of = {sid: j for j, sid in enumerate(cfg.slave_ids)}
        self.last_quick_stop: dict = {}  # how the last quick_stop_all went: broadcast_ts (all took it), retold
        # The stop latch: after a quick stop, no target or motion mode is written until the
        # controller has taken the stop in and is enabled again on purpose (clear_stops).
        self.stops = 0
        self._stops_cleared = 0
        self._confirmed_at = -math.inf  # when every drive last took a quick stop

    # ----- lifecycle -----------------------------------------------------------------
    def connect(self) -> None:
        self.link.connect()

    def connect_within(self, wait_s: float, log, retry_s: float = 0.5) -> None:
        """Open the bus, retrying for `wait_s`: in a container deployment the drives' bridge
        (or the simulated device) may start after the motor service. Said in `log`
        (`bus_unavailable` once, `bus_connected`); MotorError NO_BUS after that long."""
        deadline = time.monotonic() + wait_s
        for attempt in range(int(wait_s / retry_s) + 1):
            try:
                self.connect()
                if attempt:
                    log("bus_connected", port=self.port, after_attempts=attempt + 1)
                return
            except MotorError as exc:
                if time.monotonic() > deadline:
                    raise
                if attempt == 0:
                    log("bus_unavailable", port=self.port, error=str(exc), retry_s=retry_s, wait_s=wait_s)
                time.sleep(retry_s)
        raise MotorError("NO_BUS", f"no Modbus bus at {self.port} after {wait_s} s")

    def close(self) -> None:
        self.link.close()

    def __enter__(self) -> MotorBus:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ----- registers, by name ------------------------------------------------------------
    def read(self, slave: int, name: str) -> int:
        reg = REGISTERS[name]
        return from_words(self.link.read(slave, reg.address, reg.words, f"read {name}"), reg)

    def read_block(self, slave: int, first: str, count: int) -> list[int]:
        return self.link.read(slave, REGISTERS[first].address, count, f"read {count} from {first}")

    def write(self, slave: int, name: str, value: int) -> None:
        """Write one register after the checks (absolute values: safe to retry)."""
        self._check(slave, name, value)
        reg = REGISTERS[name]
        words = to_words(int(value), reg)
        self.link.write(slave, reg.address, words, f"write {name}={value}")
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
        self.link.write(slave, first.address, words, f"write {what}")

    def _check(self, slave: int, name: str, value: int) -> None:
        """The one place every write is judged: writable register, integer, within the limits,
        and no motion while the stop latch is set."""
        if self.stops > self._stops_cleared and (name == "target" or (name == "mode" and value in MOTION_MODES)):
            raise MotorFault("STOP_LATCHED", f"{name}={value} refused: quick-stopped and not enabled since", slave)
        if not isinstance(value, int) or isinstance(value, bool):
            raise MotorError("OUT_OF_RANGE", f"{name} must be an integer, got {value!r}", slave)
        if slave not in self._joint_of:
            raise MotorError(
                "OUT_OF_RANGE", f"slave {slave} is not one of this bus's drives {self.cfg.slave_ids}", slave
            )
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
        with self.link.urgent():
            if self.cfg.broadcast_quick_stop:
                told = self.broadcast_quick_stop()
                missed = self.missed_quick_stop()
                # (where an e-stop's time went: the call, the line free of the exchange in flight)
                self.last_quick_stop = {
                    "broadcast_ts": None if missed else told,
                    "retold": len(missed),
                    "called_ts": called,
                    "line_ts": self.link.line_taken,
                }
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

    def release(self, upto: int) -> None:
        """Lift the latch of the quick stops up to the `upto`-th only (a hand-back's own): a
        quick stop since, an e-stop's, still refuses every motion write."""
        self._stops_cleared = max(self._stops_cleared, min(int(upto), self.stops))

    def broadcast_quick_stop(self) -> float | None:
        """Mode 5 to Modbus id 0: every drive on the line, no answer (none may answer a
        broadcast). Returns when it was sent (wall clock, the logs' clock), None if it was not."""
        from pymodbus.framer import FramerRTU

        reg = REGISTERS["mode"]
        pdu = bytes([0, 6]) + reg.address.to_bytes(2, "big") + MODE_QUICK_STOP.to_bytes(2, "big")
        told = self.link.broadcast(pdu + FramerRTU.compute_CRC(pdu).to_bytes(2, "big"))
        if told is None:
            return None
        for slave in self.cfg.slave_ids:
            self._mode[slave] = MODE_QUICK_STOP
        return told

    def missed_quick_stop(self) -> list[int]:
        """The joints whose drive does not read back quick stop (or does not answer). On a
        line that has just missed an answer (`link.line_dirty`: the e-stop does not wait for the
        drain) the late answer may still come, and RTU answers carry no id: a stale one-register
        answer reading 5 would pass for a drive in quick stop. So from there on every drive
        counts as missed and is told on its own."""
        missed = []
        for joint in range(3):
            if self.link.line_dirty:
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
            raise MotorError(
                "OUT_OF_RANGE", f"joint {joint} target {math.degrees(angle):.3f} deg is outside the joint range"
            )
        self.write(self.slave(joint), "target", self.joint_to_counts(joint, angle))

    def set_torque(self, joint: int, torque_nm: float) -> None:
        """Torque-mode target at the joint, refused beyond the Table A3 torque limit."""
        motor_mnm = torque_nm / self.cfg.gear_ratio * 1000.0
        if not math.isfinite(motor_mnm) or abs(motor_mnm) > self.limits.torque_max_mNm:
            raise MotorError(
                "OUT_OF_RANGE",
                f"joint {joint} torque {torque_nm:.4f} N m exceeds the {self.limits.torque_max_mNm} mNm limit",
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
        return {
            **self.motion(joint),
            "mode": self.read(s, "mode"),
            "status": self.read(s, "status"),
            "error": self.read(s, "error"),
        }

    def timed_read(self, joint: int) -> float:
        """One register round trip in seconds (for probes)."""
        t = time.perf_counter()
        self.read(self.slave(joint), "status")
        return time.perf_counter() - t

    def execute(self, writes: list[Write], went_out: list[float] | None = None) -> list[BusFailure | QuickStopReport]:
        """Carry the controller's writes out in order; the first failure stops the rest and is
        returned as an event for the controller (with a quick-stop report, if drives were silent).
        With `went_out`, each target's instant (monotonic, the middle of its exchange) goes there."""
        for w in writes:
            try:
                match w.op:
                    case BusOp.QUICK_STOP_ALL:
                        if failures := self.quick_stop_all():
                            return [QuickStopReport(len(failures))]
                    case BusOp.RELEASE_STOP:  # a hand-back's torque mode after its own quick stop, no later one
                        self.release(*w.args)
                    case BusOp.RAMP:
                        speed, accel = w.args
                        s = self.slave(w.joint)
                        self.write(s, "ramp_speed_max", speed)
                        self.write_run(s, {"ramp_accel_max": accel, "ramp_decel_max": accel})  # 353-354: one frame
                    case BusOp.MOVE_TO:
                        before = time.monotonic()
                        self.move_to(w.joint, *w.args)
                        if went_out is not None:
                            went_out.append((before + time.monotonic()) / 2)
                    case BusOp.SET_TORQUE:
                        self.set_torque(w.joint, *w.args)
                    case BusOp.CONFIGURE:
                        self.configure(w.joint)
                    case BusOp.ENABLE_POSITION:
                        self.enable_position(w.joint)
                    case BusOp.ENABLE_TORQUE:
                        self.enable_torque(w.joint)
                    case BusOp.DISABLE:
                        self.disable(w.joint)
            except MotorError as exc:
                refused_torque = w.op == BusOp.SET_TORQUE and not isinstance(exc, MotorFault)
                return [BusFailure(exc.code, str(exc), fatal=not refused_torque)]
        return []
