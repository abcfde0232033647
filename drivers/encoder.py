"""Encoder acquisition over USB serial (pyserial): frames -> calibrated joint angles.

poll() reads what has arrived and returns the new samples; a port that errors or vanishes
is closed and reopened with exponential back-off, and the damage is counted, never fatal.
The port is a device path or a pyserial URL (`socket://host:port`).
"""

from __future__ import annotations

import select
import time
from dataclasses import dataclass

import numpy as np
import serial

from drivers.config import EncoderConfig
from drivers.encoder_protocol import FrameParser

READ_CHUNK = 4096  # bytes read at most per poll (about 0.2 s of frames at 200 Hz)


@dataclass(frozen=True)
class EncoderSample:
    seq: int
    t_us: int  # board clock
    stamp: float  # host monotonic time of reception
    counts: tuple[int, int, int, int]
    angles: np.ndarray  # (theta1A, theta1B, theta1C, theta2C), rad


class EncoderDriver:
    def __init__(self, port: str, cfg: EncoderConfig, backoff_min: float = 0.05, backoff_max: float = 1.0) -> None:
        self.port = port
        self.cfg = cfg
        self.parser = FrameParser()
        self.backoff_min, self.backoff_max = backoff_min, backoff_max
        self._backoff = backoff_min
        self._next_try = 0.0
        self._ser: serial.Serial | None = None
        self.reconnects = 0
        self.disconnects = 0
        self.latest: EncoderSample | None = None

    @property
    def connected(self) -> bool:
        return self._ser is not None

    def stale(self, now: float | None = None) -> bool:
        """True when no good frame arrived within stale_after_s: motion must stop."""
        now = time.monotonic() if now is None else now
        return self.latest is None or now - self.latest.stamp > self.cfg.stale_after_s

    def _open(self) -> bool:
        now = time.monotonic()
        if now < self._next_try:
            return False
        try:
            # A device path, or a pyserial URL (socket://host:port: a serial-to-TCP bridge,
            # e.g. the simulated device in another container).
            self._ser = serial.serial_for_url(self.port, self.cfg.baudrate, timeout=0)
        except (serial.SerialException, OSError):
            self._ser = None
            self._next_try = now + self._backoff
            self._backoff = min(self.backoff_max, self._backoff * 2)
            return False
        if self.disconnects:
            self.reconnects += 1
        self._backoff = self.backoff_min
        self.parser.reset_sequence()
        return True

    def _drop(self) -> None:
        if self._ser is not None:
            try:
                self._ser.close()
            except (serial.SerialException, OSError):
                pass
        self._ser = None
        self.disconnects += 1
        self._next_try = time.monotonic() + self._backoff

    def poll(self, timeout: float = 0.02) -> list[EncoderSample]:
        """New samples since the last call; waits up to `timeout` for the first bytes."""
        if self._ser is None and not self._open():
            time.sleep(min(timeout, max(0.0, self._next_try - time.monotonic())))
            return []
        chunks = []
        try:
            # Wait in the kernel for the first byte (a pty, a tty or a socket:// bridge all
            # have a descriptor): the bytes are read the moment they arrive, and an idle line
            # costs no wake-ups (polling in_waiting every millisecond cost the service a
            # thousand wake-ups a second and up to a millisecond per frame).
            ready, _, _ = select.select([self._ser.fileno()], [], [], timeout)
            if ready:
                # Everything there is (the port never blocks: timeout 0). A socket:// bridge
                # says 1 for "readable" whatever it holds: reading only n bytes would take
                # the stream a byte per poll.
                chunks.append(self._ser.read(max(self._ser.in_waiting, READ_CHUNK)))
        except (serial.SerialException, OSError, ValueError):
            self._drop()
            return []
        if not chunks:
            return []
        stamp = time.monotonic()
        cal = self.cfg.calibration
        out = [
            EncoderSample(f.seq, f.t_us, stamp, f.counts, cal.angles(f.counts))
            for f in self.parser.feed(b"".join(chunks))
        ]
        if out:
            self.latest = out[-1]
        return out

    def close(self) -> None:
        if self._ser is not None:
            self._ser.close()
            self._ser = None

    def stats(self) -> dict:
        return {**self.parser.stats.as_dict(), "reconnects": self.reconnects, "disconnects": self.disconnects}
