"""The simulated device: one process, the twin's state, and the two hardware faces on ptys.

- Arduino face: protocol lines at the configured rate on a pseudo-terminal, counts
  quantised to 4096 steps from the twin's joint angles and theta_2C.
- Modbus face: a pymodbus RTU server (one SimDevice per motor, slave ids from the config)
  on one pty, relayed to a second pty that clients open, since each end of a serial link
  wants a device path. Reads see the twin's live registers; writes go to the twin.
The services cannot tell it from hardware. Paths are printed and written to a JSON file.
"""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import json
import logging
import os
import signal
import time
import tty
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers.config import DeviceConfig
from drivers.encoder_protocol import format_frame
from drivers.sim.twin import MechanismTwin
from drivers.simplex import REGISTERS
from planner.geometry import Geometry

PHYSICS_HZ = 1000.0
FIRST_REGISTER = min(r.number for r in REGISTERS.values())
LAST_REGISTER = max(r.number + r.words - 1 for r in REGISTERS.values())


def open_pty() -> tuple[int, int, str]:
    """A raw, non-blocking pseudo-terminal: (master fd, slave fd, slave path)."""
    master, slave = os.openpty()
    tty.setraw(slave)
    fl = fcntl.fcntl(master, fcntl.F_GETFL)
    fcntl.fcntl(master, fcntl.F_SETFL, fl | os.O_NONBLOCK)
    return master, slave, os.ttyname(slave)


@dataclass
class SimPorts:
    encoder: str
    modbus: str

    def write(self, path: Path) -> None:
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps({"encoder": self.encoder, "modbus": self.modbus, "pid": os.getpid()}))
        os.replace(tmp, path)


class SimulatedDevice:
    """Owns the twin and serves its two faces until stopped."""

    def __init__(self, geometry: Geometry, device: DeviceConfig, start_q: np.ndarray, backlash_deg: float = 0.0) -> None:
        self.twin = MechanismTwin(geometry, device, np.asarray(start_q, dtype=float), backlash_rad=np.radians(backlash_deg))
        self.device = device
        self._stop = asyncio.Event()
        self.enc_master, self.enc_slave, enc_path = open_pty()
        self.bus_master_srv, self.bus_slave_srv, self.bus_srv_path = open_pty()
        self.bus_master_cli, self.bus_slave_cli, bus_cli_path = open_pty()
        self.ports = SimPorts(enc_path, bus_cli_path)
        self.frames_sent = 0
        self.frames_dropped = 0
        self.requests_dropped = 0

    def stop(self) -> None:
        self._stop.set()

    # ----- faces ---------------------------------------------------------------------
    async def _encoder_face(self) -> None:
        period = 1.0 / self.device.encoders.rate_hz
        cal = self.device.encoders.calibration
        seq = 0
        t0 = time.monotonic()
        nxt = t0
        while not self._stop.is_set():
            self.twin.update_passive()
            counts = cal.counts(self.twin.encoder_angles())
            frame = format_frame(seq, int((time.monotonic() - t0) * 1e6), counts)
            try:
                os.write(self.enc_master, frame)
                self.frames_sent += 1
            except (BlockingIOError, OSError):
                self.frames_dropped += 1  # nobody reading and the buffer is full: like a USB CDC
            seq += 1
            nxt += period
            await asyncio.sleep(max(0.0, nxt - time.monotonic()))

    async def _physics(self) -> None:
        dt = 1.0 / PHYSICS_HZ
        last = time.monotonic()
        while not self._stop.is_set():
            await asyncio.sleep(dt)
            now = time.monotonic()
            elapsed = min(0.05, now - last)  # a stalled loop must not teleport the joints
            last = now
            n = max(1, int(round(elapsed / dt)))
            for _ in range(n):
                self.twin.step(elapsed / n)

    def _relay(self, loop: asyncio.AbstractEventLoop) -> None:
        """Bytes between the server's pty and the clients' pty, both ways.

        A request for a slave id that is not on the line is dropped, so nothing answers it,
        as on a real RS-485 bus. (pymodbus 3.16 answers DEVICE_FAILURE for unknown ids when
        serving SimDevices, ignore_missing_devices notwithstanding.) A client writes each
        RTU request in one write, which the pty delivers in one read."""
        ids = set(self.device.motors.slave_ids)

        def pump(src: int, dst: int, from_client: bool) -> None:
            try:
                data = os.read(src, 4096)
            except (BlockingIOError, OSError):
                return
            if from_client and data and data[0] not in ids:
                self.requests_dropped += 1
                return
            with contextlib.suppress(BlockingIOError, OSError):
                os.write(dst, data)

        loop.add_reader(self.bus_master_srv, pump, self.bus_master_srv, self.bus_master_cli, False)
        loop.add_reader(self.bus_master_cli, pump, self.bus_master_cli, self.bus_master_srv, True)

    def _devices(self):
        from pymodbus.constants import ExcCodes
        from pymodbus.simulator import DataType, SimData, SimDevice

        devices = []
        for k, slave in enumerate(self.device.motors.slave_ids):

            async def action(func_code, start_address, address, count, registers, values, k=k):
                if values is None:  # read: refresh the requested registers from the twin
                    regs = self.twin.read_registers(k)
                    for i in range(count):
                        number = address + i + 1
                        registers[address - start_address + i] = regs.get(number, 0)
                    return None
                err = self.twin.write_register(k, address + 1, list(values))
                return getattr(ExcCodes, err) if err else None

            data = SimData(FIRST_REGISTER - 1, count=LAST_REGISTER - FIRST_REGISTER + 1, values=0, datatype=DataType.REGISTERS)
            devices.append(SimDevice(slave, simdata=[data], action=action))
        return devices

    async def run(self, ports_file: Path | None = None, ready: asyncio.Event | None = None) -> None:
        from pymodbus.server import ModbusSerialServer

        loop = asyncio.get_running_loop()
        self._relay(loop)
        mot = self.device.motors
        server = ModbusSerialServer(
            self._devices(),
            port=self.bus_srv_path,
            baudrate=mot.baudrate,
            parity=mot.parity,
            bytesize=mot.bytesize,
            stopbits=mot.stopbits,
        )
        tasks = [asyncio.create_task(self._encoder_face()), asyncio.create_task(self._physics())]
        serve = asyncio.create_task(server.serve_forever())
        if ports_file is not None:
            self.ports.write(ports_file)
        if ready is not None:
            ready.set()
        try:
            await self._stop.wait()
        finally:
            await server.shutdown()
            for t in tasks + [serve]:
                t.cancel()
            await asyncio.gather(*tasks, serve, return_exceptions=True)
            loop.remove_reader(self.bus_master_srv)
            loop.remove_reader(self.bus_master_cli)
            for fd in (
                self.enc_master,
                self.enc_slave,
                self.bus_master_srv,
                self.bus_slave_srv,
                self.bus_master_cli,
                self.bus_slave_cli,
            ):
                with contextlib.suppress(OSError):
                    os.close(fd)


def run_sim(geometry: Geometry, device: DeviceConfig, start_q: np.ndarray, ports_file: Path | None, backlash_deg: float = 0.0,
            announce=print) -> None:  # fmt: skip
    """Blocking entry for `qspm sim`: runs until SIGINT/SIGTERM."""
    logging.getLogger("pymodbus").setLevel(logging.ERROR)

    async def main() -> None:
        sim = SimulatedDevice(geometry, device, start_q, backlash_deg)
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, sim.stop)
        ready = asyncio.Event()
        runner = asyncio.create_task(sim.run(ports_file, ready))
        await ready.wait()
        announce(sim.ports)
        await runner

    asyncio.run(main())
