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
from planner.kinematics import Kinematics
from planner.rotations import matrix_to_quat
from schemas.messages import MSGPACK, ArmMeasuredCp, EncodersMeasuredJs, encode
from services.config import StackConfig, load_device_and_geometry
from services.keys import Keys
from services.log import EventLog
from services.runtime import device_port, service_main

CP_BATCH_S = 0.02  # arm/measured_cp: every reading's pose, published in batches this far apart


def measured_cps(kin: Kinematics, q: np.ndarray, theta2c: np.ndarray, stamps: list[float]) -> list[ArmMeasuredCp | None]:
    """The poses of a batch of readings, one vectorised forward kinematics: FK costs ~6 ms
    per call whatever the batch, so one call per reading at 200 Hz took more than a core."""
    r, resid = kin.fk_theta2c(q, theta2c)
    good = np.isfinite(resid) & (resid <= 1e-2)
    out: list[ArmMeasuredCp | None] = [None] * len(q)
    if not good.any():
        return out
    idx = np.flatnonzero(good)
    rg, qg = r[idx], q[idx]
    pose, quat = kin.pose(rg), matrix_to_quat(kin.ee_rotation(rg))
    eta, mode = kin.eta(qg, rg), kin.modes(qg, rg)
    for k, i in enumerate(idx):
        out[i] = ArmMeasuredCp(stamp=stamps[i], zxz=pose[k].tolist(), quaternion=quat[k].tolist(), eta=float(eta[k]),
                               mode=int(mode[k]))  # fmt: skip
    return out


def serve(cfg: StackConfig, log: EventLog):
    loaded = load_device_and_geometry(cfg)
    device, kin = loaded.device, Kinematics(loaded.geometry)
    keys = Keys(cfg.dev)

    def loop(session: zenoh.Session, stop: threading.Event, announce: Callable[[], None]) -> None:
        port = device_port(cfg, "encoder")
        pub_js = session.declare_publisher(keys.encoders_js, encoding=MSGPACK)
        pub_cp = session.declare_publisher(keys.arm_cp, encoding=MSGPACK)
        drv = EncoderDriver(port, device.encoders)
        announce()
        connected = False
        pending: list = []  # readings whose pose is not published yet
        last_cp = 0.0
        try:
            while not stop.is_set():
                if drv.connected != connected:
                    connected = drv.connected
                    log("encoder_connected" if connected else "encoder_lost", port=port, stats=drv.stats())
                for s in drv.poll(0.02):  # the joint readings at once: the motor watchdog reads them
                    q = s.angles[:3]
                    pub_js.put(
                        encode(
                            EncodersMeasuredJs(
                                seq=s.seq, stamp=s.stamp, q=q.tolist(), theta2c=float(s.angles[3]), counts=list(s.counts)
                            )
                        )  # fmt: skip
                    )
                    pending.append(s)
                if pending and time.monotonic() - last_cp >= CP_BATCH_S:  # every pose, in batches
                    batch, pending = pending, []
                    last_cp = time.monotonic()
                    angles = np.array([s.angles for s in batch])
                    for cp in measured_cps(kin, angles[:, :3], angles[:, 3], [s.stamp for s in batch]):
                        if cp is not None:
                            pub_cp.put(encode(cp))
                if not drv.connected:
                    time.sleep(0.01)
        finally:
            drv.close()
            pub_js.undeclare()
            pub_cp.undeclare()

    return loop


def main(argv: list[str] | None = None) -> int:
    return service_main("encoder", __doc__.splitlines()[0], lambda cfg, _args, log: serve(cfg, log), argv)


if __name__ == "__main__":
    raise SystemExit(main())
