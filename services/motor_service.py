"""Motor control service: owns the drives, executes certified paths, stops on stale data.

Zenoh callbacks only validate messages and queue them; one control thread owns the Modbus
bus, so commands never interleave. Safety rules:
- a move_jp path is certified again against A3 here, and must start where the device is;
- while enabled, no encoder sample for `watchdog_s` means quick stop and FAULT;
- estop means quick stop and FAULT; only an explicit `enable` leaves FAULT;
- every drive write is range-checked by the driver before it is sent.
Execution strategies (SPEC 6): `paper` ramps each drive independently to each waypoint and
switches when all joints are within the tolerance; `synchronized` scales each drive's ramp
speed and acceleration per segment so all joints arrive together, following the straight
certified segments. The tube deviation (distance of the measured state from the certified
polyline) is reported.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh

from drivers.config import load_device
from drivers.simplex import STATUS_TARGET_REACHED, MotorBus, MotorError
from planner.aspect import load_or_build
from planner.certify import Certifier
from planner.geometry import load_geometry
from planner.validity import ValidityChecker
from schemas.messages import (
    MSGPACK,
    EncodersMeasuredJs,
    ErrorInfo,
    Estop,
    MotorsMeasuredJs,
    MoveJp,
    OperatingState,
    SchemaError,
    ServoJf,
    StateCommand,
    decode,
    encode,
    mime_of,
)
from services.common import Keys, StackConfig, read_ports, service_main

START_TOLERANCE = math.radians(1.0)  # a path must start within this of the measured state


def distance_to_polyline(q: np.ndarray, wp: np.ndarray) -> float:
    a, b = wp[:-1], wp[1:]
    d = b - a
    t = np.clip(np.einsum("ij,ij->i", q - a, d) / np.maximum(np.einsum("ij,ij->i", d, d), 1e-18), 0, 1)
    return float(np.min(np.linalg.norm(a + t[:, None] * d - q, axis=1)))


@dataclass
class ActiveMove:
    move_id: str
    waypoints: np.ndarray
    strategy: str
    tolerance: float
    index: int = 1  # the waypoint being approached
    sent: bool = False
    tube: float = 0.0
    started: float = field(default_factory=time.monotonic)


class MotorController:
    """The control logic, bus-facing; `tick()` runs one control cycle. No Zenoh in here."""

    def __init__(self, bus: MotorBus, certifier: Certifier, watchdog_s: float) -> None:
        self.bus = bus
        self.certifier = certifier
        self.watchdog_s = watchdog_s
        self.state = "DISABLED"
        self.control = "off"
        self.last_error: ErrorInfo | None = None
        self.move: ActiveMove | None = None
        self._latest: tuple[np.ndarray | None, float] = (None, 0.0)
        self.limits = bus.limits
        self.finished: list[str] = []  # moves completed (for the state message)

    # ----- inputs ------------------------------------------------------------------------
    def on_encoders(self, q: np.ndarray, stamp: float) -> None:
        """Called from the Zenoh thread at the sensor rate: one atomic assignment, no queue,
        so 200 Hz of samples can never crowd a command out."""
        self._latest = (q, stamp)

    @property
    def q(self) -> np.ndarray | None:
        return self._latest[0]

    @property
    def q_stamp(self) -> float:
        return self._latest[1]

    def fresh(self) -> bool:
        return self.q is not None and time.monotonic() - self.q_stamp <= self.watchdog_s

    def _error(self, code: str, message: str) -> None:
        self.last_error = ErrorInfo(code, message)

    def command(self, cmd: str) -> None:
        try:
            if cmd == "enable":
                if not self.fresh():
                    return self._error("STALE_STATE", "no fresh encoder data: refusing to enable")
                for j in range(3):
                    self.bus.configure(j)
                    self.bus.enable_position(j)
                self.state, self.control, self.last_error = "ENABLED", "position", None
            elif cmd == "disable":
                self.move = None
                for j in range(3):
                    self.bus.disable(j)
                self.state, self.control = "DISABLED", "off"
            elif cmd in ("position_mode", "torque_mode"):
                if self.state != "ENABLED":
                    return self._error("INVALID_STATE", f"{cmd} needs the ENABLED state (now {self.state})")
                wanted = "position" if cmd == "position_mode" else "torque"
                if self.control == wanted:
                    return None  # idempotent: a repeated mode command must not abort a running move
                self.move = None
                for j in range(3):
                    self.bus.configure(j)
                    (self.bus.enable_position if cmd == "position_mode" else self.bus.enable_torque)(j)
                self.control = "position" if cmd == "position_mode" else "torque"
            elif cmd == "stop":
                self.move = None
                self.bus.quick_stop_all()
                if self.state == "ENABLED":
                    self.state = "PAUSED"
        except MotorError as exc:
            self._fault(exc.code, str(exc))

    def estop(self, reason: str) -> None:
        self.move = None
        failures = self.bus.quick_stop_all()
        self.state = "FAULT"
        self._error("ESTOP", reason or "emergency stop" + (f"; {len(failures)} drives did not answer" if failures else ""))

    def _fault(self, code: str, message: str) -> None:
        self.move = None
        self.bus.quick_stop_all()
        self.state = "FAULT"
        self._error(code, message)

    def start_move(self, msg: MoveJp) -> None:
        if self.state != "ENABLED" or self.control != "position":
            return self._error("INVALID_STATE", f"move_jp needs ENABLED position control (now {self.state}/{self.control})")
        if self.move is not None:
            return self._error("BUSY", f"move {self.move.move_id} is running")
        if not self.fresh():
            return self._error("STALE_STATE", "no fresh encoder data")
        wp = np.asarray(msg.waypoints, dtype=float)
        if np.linalg.norm(wp[0] - self.q) > START_TOLERANCE:
            return self._error("START_MISMATCH", "the path does not start at the measured state")
        cert = self.certifier.certify(wp)  # never move along a path not certified here
        if not cert.ok:
            return self._error("PATH_NOT_CERTIFIED", f"path refused: {cert.failure}")
        self.move = ActiveMove(msg.move_id, wp, msg.strategy, msg.tolerance)
        self.last_error = None

    def servo(self, effort: list[float]) -> None:
        if self.state != "ENABLED" or self.control != "torque":
            return self._error("INVALID_STATE", "servo_jf needs ENABLED torque control")
        if not self.fresh():
            return self._error("STALE_STATE", "no fresh encoder data")
        try:
            for j in range(3):
                self.bus.set_torque(j, float(effort[j]))
        except MotorError as exc:
            self._error(exc.code, str(exc))

    # ----- the control cycle -------------------------------------------------------------
    def tick(self) -> None:
        if self.state == "ENABLED" and not self.fresh():
            return self._fault("STALE_STATE", "encoder data stale: motors stopped")
        mv = self.move
        if mv is None or self.q is None:
            return
        try:
            mv.tube = max(mv.tube, distance_to_polyline(self.q, mv.waypoints))
            goal = mv.waypoints[mv.index]
            if not mv.sent:
                self._send_segment(mv, goal)
                mv.sent = True
            if np.max(np.abs(self.q - goal)) <= mv.tolerance:
                if mv.index + 1 < len(mv.waypoints):
                    mv.index += 1
                    mv.sent = False
                elif all(self.bus.read(self.bus.slave(j), "status") & STATUS_TARGET_REACHED for j in range(3)):
                    self.finished.append(mv.move_id)
                    self.finished = self.finished[-16:]
                    self.move = None
        except MotorError as exc:
            self._fault(exc.code, str(exc))

    def _send_segment(self, mv: ActiveMove, goal: np.ndarray) -> None:
        lo, hi = self.certifier.checker.geometry.joint_lower, self.certifier.checker.geometry.joint_upper
        lim = self.limits
        delta = np.abs(goal - self.q)
        scale = delta / max(float(delta.max()), 1e-12) if mv.strategy == "synchronized" else np.ones(3)
        for j in range(3):
            s = self.bus.slave(j)
            # Same-shape trapezoids scaled by each joint's share: all arrive together.
            self.bus.write(s, "ramp_speed_max", max(1, int(lim.ramp_speed_raw * scale[j])))
            self.bus.write(s, "ramp_accel_max", max(1, int(lim.ramp_accel_raw * scale[j])))
            self.bus.write(s, "ramp_decel_max", max(1, int(lim.ramp_accel_raw * scale[j])))
            self.bus.move_to(j, float(goal[j]), float(lo[j]), float(hi[j]))

    def snapshot(self) -> OperatingState:
        mv = self.move
        return OperatingState(
            stamp=time.monotonic(),
            state=self.state,
            is_busy=mv is not None,
            control=self.control,
            last_error=self.last_error,
            move_id=mv.move_id if mv else (self.finished[-1] if self.finished else None),
            move_progress=(mv.index - 1) / max(1, len(mv.waypoints) - 1) if mv else (1.0 if self.finished else 0.0),
            tube_deviation=mv.tube if mv else None,
        )


def serve(cfg: StackConfig):
    device = load_device(cfg.device_config or None)
    geometry = load_geometry(cfg.geometry or None)
    checker = ValidityChecker(geometry)
    aspect, _ = load_or_build(checker)
    certifier = Certifier(checker, aspect)
    # Load the compiled kernels now: the liveliness token (declared after this) means ready,
    # and the first move_jp must not wait seconds for its certification.
    home = geometry.q_home
    certifier.certify(np.vstack([home + np.radians([2.0, -2.0, 2.0]), home]))
    keys = Keys(cfg.dev)

    def loop(session: zenoh.Session, stop: threading.Event) -> None:
        ports = read_ports(cfg.ports_file)
        inbox: queue.Queue = queue.Queue(maxsize=256)
        bus = MotorBus(ports["modbus"], device.motors, tuple(float(x) for x in geometry.q_home))
        bus.connect()
        ctl = MotorController(bus, certifier, cfg.watchdog_s)
        pub_state = session.declare_publisher(keys.operating_state, encoding=MSGPACK)
        pub_js = session.declare_publisher(keys.motors_js, encoding=MSGPACK)

        def handler(kind):
            def on_sample(sample: zenoh.Sample) -> None:
                try:
                    msg = decode(sample.payload.to_bytes(), kind, mime_of(sample.encoding))
                except SchemaError as exc:
                    if kind is Estop:  # an e-stop stops, whatever its payload
                        msg = Estop(reason=f"malformed e-stop honoured ({exc.message})")
                    else:
                        if kind is not EncodersMeasuredJs:
                            inbox.put_nowait(("error", exc))
                        return
                if kind is EncodersMeasuredJs:
                    ctl.on_encoders(np.asarray(msg.q), time.monotonic())
                    return
                try:
                    inbox.put((kind.__name__, msg), timeout=0.5)  # commands are never dropped silently
                except queue.Full:
                    ctl.last_error = ErrorInfo("BUSY", f"command queue full: {kind.__name__} dropped")

            return on_sample

        subs = [
            session.declare_subscriber(keys.encoders_js, handler(EncodersMeasuredJs)),
            session.declare_subscriber(keys.state_command, handler(StateCommand)),
            session.declare_subscriber(keys.move_jp, handler(MoveJp)),
            session.declare_subscriber(keys.servo_jf, handler(ServoJf)),
            session.declare_subscriber(keys.estop, handler(Estop)),
        ]
        period = 1.0 / cfg.state_hz
        next_pub = 0.0
        try:
            for j in range(3):
                bus.configure(j)
                bus.disable(j)
            while not stop.is_set():
                deadline = time.monotonic() + 0.005
                while True:
                    try:
                        kind, msg = inbox.get(timeout=max(0.0, deadline - time.monotonic()))
                    except queue.Empty:
                        break
                    if kind == "StateCommand":
                        ctl.command(msg.command)
                    elif kind == "MoveJp":
                        ctl.start_move(msg)
                    elif kind == "ServoJf":
                        ctl.servo(msg.effort)
                    elif kind == "Estop":
                        ctl.estop(msg.reason)
                    elif kind == "error":
                        ctl.last_error = ErrorInfo(msg.code, msg.message)
                ctl.tick()
                now = time.monotonic()
                if now >= next_pub:
                    next_pub = now + period
                    pub_state.put(encode(ctl.snapshot()))
                    try:
                        st = [bus.state(j) for j in range(3)]
                        g = device.motors.gear_ratio
                        pub_js.put(
                            encode(
                                MotorsMeasuredJs(
                                    stamp=now,
                                    position=[(s["position"] - geometry.q_home[j]) * g for j, s in enumerate(st)],
                                    velocity=[s["velocity"] * g for s in st],
                                    effort=[s["torque_mNm"] / 1000.0 for s in st],
                                )
                            )
                        )
                    except MotorError as exc:
                        ctl._fault(exc.code, str(exc))
        finally:
            for s in subs:
                s.undeclare()
            try:
                bus.quick_stop_all()
                for j in range(3):
                    bus.disable(j)
            except MotorError:
                pass
            pub_state.put(encode(OperatingState(stamp=time.monotonic(), state="DISABLED", is_busy=False, control="off")))
            bus.close()

    return loop


def main(argv: list[str] | None = None) -> None:
    service_main("motor", __doc__.splitlines()[0], lambda cfg, _args: serve(cfg), argv)


if __name__ == "__main__":
    main()
