"""Motor control service: owns the drives and runs services/motor_controller.py over Zenoh.

Zenoh callbacks only validate messages and queue them (encoder samples go to a latest-value
slot, so 200 Hz of them never crowd a command out); one control thread owns the Modbus bus,
feeds the controller, and executes the writes it returns in order. A failed write goes back
to the controller as a `BusFailure`, which faults it (quick stop on every drive).
"""

from __future__ import annotations

import queue
import threading
import time

import numpy as np
import zenoh

from drivers.simplex import STATUS_TARGET_REACHED, JointFrame, MotorBus, MotorError, MotorFault
from planner.aspect import load_or_build
from planner.certify import Certifier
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
from services.config import StackConfig, load_device_and_geometry
from services.keys import Keys
from services.log import EventLog
from services.motor_controller import BusFailure, MotorController, QuickStopReport, Refused, Write
from services.runtime import read_ports, service_main

COMMAND_WINDOW_S = 0.005  # per cycle, commands are taken for this long before the tick


def execute(bus: MotorBus, writes: list[Write]) -> list:
    """Carry the controller's writes out in order; the first failure stops the rest and is
    returned as an event for the controller (with a quick-stop report, if drives were silent)."""
    for w in writes:
        try:
            if w.op == "quick_stop_all":
                failures = bus.quick_stop_all()
                if failures:
                    return [QuickStopReport(len(failures))]
            elif w.op == "ramp":
                speed, accel = w.args
                s = bus.slave(w.joint)
                bus.write(s, "ramp_speed_max", speed)
                bus.write(s, "ramp_accel_max", accel)
                bus.write(s, "ramp_decel_max", accel)
            else:
                getattr(bus, w.op)(w.joint, *w.args)
        except MotorError as exc:
            refused_torque = w.op == "set_torque" and not isinstance(exc, MotorFault)
            return [BusFailure(exc.code, str(exc), fatal=not refused_torque)]
    return []


def serve(cfg: StackConfig, log: EventLog):
    loaded = load_device_and_geometry(cfg)
    device, geometry = loaded.device, loaded.geometry
    checker = ValidityChecker(geometry)
    aspect, _ = load_or_build(checker)
    certifier = Certifier(checker, aspect)
    # Load the compiled kernels now: the liveliness token (declared after this) means ready,
    # and the first move_jp must not wait seconds for its certification.
    home = geometry.q_home
    certifier.certify(np.vstack([home + np.radians([2.0, -2.0, 2.0]), home]))
    keys = Keys(cfg.dev)
    frame = JointFrame.of(geometry.q_home, geometry.joint_lower, geometry.joint_upper)

    def loop(session: zenoh.Session, stop: threading.Event) -> None:
        ports = read_ports(cfg.ports_file)
        inbox: queue.Queue = queue.Queue(maxsize=256)
        bus = MotorBus(ports["modbus"], device.motors, frame)
        bus.connect()
        ctl = MotorController(bus.limits, certifier.certify, cfg.watchdog_s, time.monotonic)
        pub_state = session.declare_publisher(keys.operating_state, encoding=MSGPACK)
        pub_js = session.declare_publisher(keys.motors_js, encoding=MSGPACK)

        def on_encoders(sample: zenoh.Sample) -> None:
            try:
                msg = decode(sample.payload.to_bytes(), EncodersMeasuredJs, mime_of(sample.encoding))
            except SchemaError:
                return
            ctl.on_encoders(np.asarray(msg.q), time.monotonic())

        def handler(kind):
            def on_sample(sample: zenoh.Sample) -> None:
                try:
                    msg = decode(sample.payload.to_bytes(), kind, mime_of(sample.encoding))
                except SchemaError as exc:
                    log("refused", key=str(sample.key_expr), code=exc.code, message=exc.message)
                    # An e-stop stops, whatever its payload; anything else is only remembered.
                    if kind is Estop:
                        msg = Estop(reason=f"malformed e-stop honoured ({exc.message})")
                    else:
                        msg = Refused(exc.code, exc.message)
                try:
                    inbox.put(msg, timeout=0.5)  # commands are never dropped silently
                except queue.Full:  # said in the state message and the log (an atomic assignment)
                    ctl.last_error = ErrorInfo("BUSY", f"command queue full: {kind.__name__} dropped")
                    log("dropped", key=str(sample.key_expr))

            return on_sample

        subs = [
            session.declare_subscriber(keys.encoders_js, on_encoders),
            session.declare_subscriber(keys.state_command, handler(StateCommand)),
            session.declare_subscriber(keys.move_jp, handler(MoveJp)),
            session.declare_subscriber(keys.servo_jf, handler(ServoJf)),
            session.declare_subscriber(keys.estop, handler(Estop)),
        ]

        def apply(writes: list[Write]) -> None:
            """Execute, feeding failures back; bounded: a fault's quick stop ends the chain."""
            for _ in range(3):
                events = execute(bus, writes)
                if not events:
                    return
                before = (ctl.state, ctl.last_error)
                writes = [w for ev in events for w in ctl.handle(ev)]
                if ctl.state != before[0]:
                    log("fault", code=ctl.last_error.code, message=ctl.last_error.message)

        def step(msg) -> None:
            before = (ctl.state, ctl.control)
            apply(ctl.handle(msg))
            if (ctl.state, ctl.control) != before:
                log("state", state=ctl.state.value, control=ctl.control, cause=type(msg).__name__,
                    error=None if ctl.last_error is None else ctl.last_error.code)  # fmt: skip
            elif isinstance(msg, MoveJp):
                ok = ctl.move is not None and ctl.move.move_id == msg.move_id
                log("move_accepted" if ok else "move_refused", move_id=msg.move_id,
                    error=None if ok or ctl.last_error is None else ctl.last_error.code)  # fmt: skip

        period = 1.0 / cfg.state_hz
        next_pub = 0.0
        try:
            apply([w for j in range(3) for w in (Write("configure", j), Write("disable", j))])
            while not stop.is_set():
                deadline = time.monotonic() + COMMAND_WINDOW_S
                while True:
                    try:
                        msg = inbox.get(timeout=max(0.0, deadline - time.monotonic()))
                    except queue.Empty:
                        break
                    step(msg)
                reached = None
                if ctl.wants_drive_status():
                    try:
                        reached = all(bus.read(bus.slave(j), "status") & STATUS_TARGET_REACHED for j in range(3))
                    except MotorError as exc:
                        apply(ctl.handle(BusFailure(exc.code, str(exc))))
                was = ctl.state
                apply(ctl.tick(reached))
                if ctl.state != was:
                    log("state", state=ctl.state.value, control=ctl.control, cause="tick", error=ctl.last_error.code)
                now = time.monotonic()
                if now >= next_pub:
                    next_pub = now + period
                    pub_state.put(encode(ctl.snapshot()))
                    try:
                        pub_js.put(encode(_measured_js(bus, device.motors.gear_ratio, geometry.q_home, now)))
                    except MotorError as exc:
                        apply(ctl.handle(BusFailure(exc.code, str(exc))))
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


def _measured_js(bus: MotorBus, gear_ratio: float, home: np.ndarray, now: float) -> MotorsMeasuredJs:
    st = [bus.state(j) for j in range(3)]
    return MotorsMeasuredJs(
        stamp=now,
        position=[(s["position"] - home[j]) * gear_ratio for j, s in enumerate(st)],
        velocity=[s["velocity"] * gear_ratio for s in st],
        effort=[s["torque_mNm"] / 1000.0 for s in st],
    )


def main(argv: list[str] | None = None) -> int:
    return service_main("motor", __doc__.splitlines()[0], lambda cfg, _args, log: serve(cfg, log), argv)


if __name__ == "__main__":
    raise SystemExit(main())
