"""Encoder acquisition service: encoder board -> encoders/measured_js (+ arm/measured_cp).

Every sample the driver delivers is published at the sensor rate; the pose comes from FK of
the full reading (Q, theta_2C) in the operating mode.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np
import zenoh

from drivers.encoder import EncoderDriver
from planner.geometry import Geometry
from planner.kernels.pose import leg_arrays, measured_poses
from planner.kinematics import Kinematics
from schemas.messages import MSGPACK, ArmMeasuredCp, EncodersMeasuredJs, encode
from services.config import StackConfig, load_device_and_geometry
from services.keys import Keys
from services.log import EventLog
from services.runtime import device_port, serve_node, service_main
from services.warmup import compiling

FEED_PRIORITY = zenoh.Priority.INTERACTIVE_HIGH
CP_BATCH_S = 0.02  # arm/measured_cp: every reading's pose, published in batches this far apart


def pose_args(kin: Kinematics) -> tuple:
    """The geometry arguments of kernels.pose.measured_poses for one mechanism."""
    g = kin.geometry
    signs = np.ascontiguousarray(g.mode_signs, dtype=float)
    return (
        *leg_arrays(kin),
        float(g.theta2c_offset),
        signs[g.operating_mode - 1].copy(),
        signs,
        np.ascontiguousarray(kin.ee_offset, dtype=float),
    )


def compile_poses(geometry: Geometry) -> tuple:
    """Load (or compile) the pose kernel now, not on the first reading; its arguments."""
    args = pose_args(Kinematics(geometry))
    measured_poses(np.zeros((1, 3)), np.zeros(1), *args)
    return args


def measured_cps(args: tuple, q: np.ndarray, theta2c: np.ndarray, stamps: list[float]) -> list[ArmMeasuredCp | None]:
    """The poses of a batch of readings (FK from (Q, theta_2C) in the operating mode), one
    compiled call (kernels.pose.measured_poses: this runs at real-time priority, where numpy's
    per-call overhead would take a large share of a core); None where FK does not close the loop."""
    resid, pose, quat, eta, mode = measured_poses(
        np.ascontiguousarray(q, dtype=float), np.ascontiguousarray(theta2c, dtype=float), *args
    )
    out: list[ArmMeasuredCp | None] = [None] * len(q)
    for i in np.flatnonzero(np.isfinite(resid) & (resid <= 1e-2)).tolist():
        out[i] = ArmMeasuredCp(
            stamp=stamps[i], zxz=pose[i].tolist(), quaternion=quat[i].tolist(), eta=float(eta[i]), mode=int(mode[i])
        )
    return out


class EncoderNode:
    """The encoder board's readings onto encoders/measured_js at once, and their poses onto
    arm/measured_cp in batches."""

    def __init__(self, cfg: StackConfig, session: zenoh.Session, device, cp_args: tuple, log: EventLog) -> None:
        keys = Keys(cfg.dev)
        self.log, self.cp_args = log, cp_args
        self.port = device_port(cfg, "encoder")
        # The feed the motor watchdog reads: ahead of every data-priority message on each link
        # (Zenoh keeps one queue per priority, the router's included: a flood of puts on other
        # keys does not hold it back; only an e-stop, REAL_TIME, goes first), express (not held
        # for batching), and dropped rather than blocking this loop (the next reading supersedes it).
        self.pub_js = session.declare_publisher(
            keys.encoders_js,
            encoding=MSGPACK,
            priority=FEED_PRIORITY,
            express=True,
            congestion_control=zenoh.CongestionControl.DROP,
        )
        self.pub_cp = session.declare_publisher(keys.arm_cp, encoding=MSGPACK)
        self.drv = EncoderDriver(self.port, device.encoders)
        self.pending: list = []  # readings whose pose is not published yet
        self.last_cp = 0.0

    def run(self, stop: threading.Event, announce: Callable[[], None]) -> None:
        announce()
        connected = False
        while not stop.is_set():
            if self.drv.connected != connected:
                connected = self.drv.connected
                self.log("encoder_connected" if connected else "encoder_lost", port=self.port, stats=self.drv.stats())
            self.cycle()
            if not self.drv.connected:
                time.sleep(0.01)

    def cycle(self) -> None:
        for s in self.drv.poll(0.02):  # the joint readings at once: the motor watchdog reads them
            js = EncodersMeasuredJs(
                seq=s.seq, stamp=s.stamp, q=s.angles[:3].tolist(), theta2c=float(s.angles[3]), counts=list(s.counts)
            )
            self.pub_js.put(encode(js))
            self.pending.append(s)
        if self.pending and time.monotonic() - self.last_cp >= CP_BATCH_S:  # every pose, in batches
            batch, self.pending = self.pending, []
            self.last_cp = time.monotonic()
            angles = np.array([s.angles for s in batch])
            for cp in measured_cps(self.cp_args, angles[:, :3], angles[:, 3], [s.stamp for s in batch]):
                if cp is not None:
                    self.pub_cp.put(encode(cp))

    def close(self) -> None:
        self.drv.close()
        self.pub_js.undeclare()
        self.pub_cp.undeclare()


def serve(cfg: StackConfig, log: EventLog):
    loaded = load_device_and_geometry(cfg)
    with compiling(log, "encoder"):
        device, cp_args = loaded.device, compile_poses(loaded.geometry)
    return serve_node(lambda session: EncoderNode(cfg, session, device, cp_args, log))


def main(argv: list[str] | None = None) -> int:
    return service_main("encoder", __doc__.splitlines()[0], lambda cfg, _args, log: serve(cfg, log), argv)


if __name__ == "__main__":
    raise SystemExit(main())
