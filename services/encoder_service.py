"""Encoder acquisition service: encoder board -> encoders/measured_js (+ arm/measured_cp).

Every sample the driver delivers is published at the sensor rate; the pose comes from FK of
the full reading (Q, theta_2C) in the operating mode.
"""

from __future__ import annotations

import threading
import time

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


def measured_cp(kin: Kinematics, q: np.ndarray, theta2c: float, stamp: float) -> ArmMeasuredCp | None:
    r, resid = kin.fk_theta2c(q[None], np.array([theta2c]))
    if not np.isfinite(resid[0]) or resid[0] > 1e-2:
        return None
    pose = kin.pose(r)[0]
    return ArmMeasuredCp(
        stamp=stamp,
        zxz=pose.tolist(),
        quaternion=matrix_to_quat(kin.ee_rotation(r))[0].tolist(),
        eta=float(kin.eta(q[None], r)[0]),
        mode=int(kin.modes(q[None], r)[0]),
    )


def serve(cfg: StackConfig, log: EventLog):
    loaded = load_device_and_geometry(cfg)
    device, kin = loaded.device, Kinematics(loaded.geometry)
    keys = Keys(cfg.dev)

    def loop(session: zenoh.Session, stop: threading.Event) -> None:
        port = device_port(cfg, "encoder")
        pub_js = session.declare_publisher(keys.encoders_js, encoding=MSGPACK)
        pub_cp = session.declare_publisher(keys.arm_cp, encoding=MSGPACK)
        drv = EncoderDriver(port, device.encoders)
        connected = False
        try:
            while not stop.is_set():
                if drv.connected != connected:
                    connected = drv.connected
                    log("encoder_connected" if connected else "encoder_lost", port=port, stats=drv.stats())
                for s in drv.poll(0.02):
                    q = s.angles[:3]
                    pub_js.put(
                        encode(
                            EncodersMeasuredJs(
                                seq=s.seq, stamp=s.stamp, q=q.tolist(), theta2c=float(s.angles[3]), counts=list(s.counts)
                            )
                        )  # fmt: skip
                    )
                    cp = measured_cp(kin, q, float(s.angles[3]), s.stamp)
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
