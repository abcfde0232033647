"""The encoder board's line protocol (docs/deployment.md), without any I/O.

One ASCII line per sample, NMEA-style:  $QE,<seq>,<t_us>,<c1>,<c2>,<c3>,<c4>*<XX>\\r\\n
with counts 0..4095 for theta1A, theta1B, theta1C, theta2C and XX the hex XOR of the bytes
between '$' and '*'. The parser is incremental (feed it whatever bytes arrived), survives
garbage, split and merged lines and bad checksums, and counts every kind of damage.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

COUNTS_PER_REV = 4096
TALKER = b"QE"
MAX_LINE = 96  # longest valid line is ~50 bytes; anything longer is garbage
SEQ_MOD = 1 << 32  # the board's sequence counter is a uint32


def checksum(payload: bytes) -> int:
    """XOR of the payload bytes (those between '$' and '*')."""
    x = 0
    for b in payload:
        x ^= b
    return x


def format_frame(seq: int, t_us: int, counts: tuple[int, int, int, int] | list[int]) -> bytes:
    """One protocol line, as the board sends it."""
    if len(counts) != 4 or not all(0 <= int(c) < COUNTS_PER_REV for c in counts):
        raise ValueError(f"four counts in 0..{COUNTS_PER_REV - 1} expected, got {counts}")
    payload = b"QE,%d,%d,%d,%d,%d,%d" % (seq % SEQ_MOD, t_us % SEQ_MOD, *(int(c) for c in counts))
    return b"$" + payload + b"*%02X\r\n" % checksum(payload)


@dataclass(frozen=True)
class EncoderFrame:
    seq: int
    t_us: int
    counts: tuple[int, int, int, int]


@dataclass
class ParserStats:
    """Damage counters: none of them is fatal."""

    frames: int = 0
    bad_checksum: int = 0
    malformed: int = 0
    garbage_bytes: int = 0
    overlong: int = 0
    seq_gaps: int = 0  # number of gaps seen
    frames_missed: int = 0  # frames lost inside those gaps

    @property
    def bad_frames(self) -> int:
        return self.bad_checksum + self.malformed + self.overlong

    def as_dict(self) -> dict:
        return {**self.__dict__, "bad_frames": self.bad_frames}


@dataclass
class FrameParser:
    """Incremental parser: feed(bytes) -> complete, checked frames."""

    stats: ParserStats = field(default_factory=ParserStats)
    _buf: bytearray = field(default_factory=bytearray)
    _last_seq: int | None = None

    def reset_sequence(self) -> None:
        """Forget the last sequence number (after a reconnect the board may restart)."""
        self._last_seq = None

    def feed(self, data: bytes) -> list[EncoderFrame]:
        self._buf += data
        out: list[EncoderFrame] = []
        while True:
            start = self._buf.find(b"$")
            if start < 0:
                self.stats.garbage_bytes += len(self._buf)
                self._buf.clear()
                return out
            if start:
                self.stats.garbage_bytes += start
                del self._buf[:start]
            end = self._buf.find(b"\n", 1)
            nxt = self._buf.find(b"$", 1)
            if 0 < nxt and (end < 0 or nxt < end):
                # A new frame starts before this one ended: the line was cut short.
                self.stats.malformed += 1
                del self._buf[:nxt]
                continue
            if end < 0:
                if len(self._buf) > MAX_LINE:
                    self.stats.overlong += 1
                    self._buf.clear()
                return out
            line = bytes(self._buf[: end + 1])
            del self._buf[: end + 1]
            frame = self._parse_line(line)
            if frame is not None:
                out.append(frame)

    def _parse_line(self, line: bytes) -> EncoderFrame | None:
        if len(line) > MAX_LINE:
            self.stats.overlong += 1
            return None
        body = line.rstrip(b"\r\n")
        star = body.rfind(b"*")
        if not body.startswith(b"$") or star < 0 or len(body) - star != 3:
            self.stats.malformed += 1
            return None
        payload = body[1:star]
        try:
            want = int(body[star + 1 :], 16)
        except ValueError:
            self.stats.malformed += 1
            return None
        if checksum(payload) != want:
            self.stats.bad_checksum += 1
            return None
        parts = payload.split(b",")
        if len(parts) != 7 or parts[0] != TALKER:
            self.stats.malformed += 1
            return None
        try:
            seq, t_us, *counts = (int(p) for p in parts[1:])
        except ValueError:
            self.stats.malformed += 1
            return None
        if not all(0 <= c < COUNTS_PER_REV for c in counts) or seq < 0 or t_us < 0:
            self.stats.malformed += 1
            return None
        if self._last_seq is not None:
            gap = (seq - self._last_seq - 1) % SEQ_MOD
            if gap:
                self.stats.seq_gaps += 1
                self.stats.frames_missed += gap
        self._last_seq = seq
        self.stats.frames += 1
        return EncoderFrame(seq, t_us, (counts[0], counts[1], counts[2], counts[3]))


@dataclass(frozen=True)
class EncoderCalibration:
    """Counts -> joint angles: angle = home + sign * wrap(count - zero) * 2 pi / 4096.

    `home_rad` is the joint reading when the count equals `zero_counts`; angles are
    continuous (unwrapped) within home +/- 180 deg, as the kinematic model wants."""

    sign: tuple[int, int, int, int]
    zero_counts: tuple[int, int, int, int]
    home_rad: tuple[float, float, float, float]

    def __post_init__(self) -> None:
        if any(s not in (-1, 1) for s in self.sign):
            raise ValueError(f"signs must be +1/-1, got {self.sign}")
        if any(not 0 <= z < COUNTS_PER_REV for z in self.zero_counts):
            raise ValueError(f"zero counts must be in 0..4095, got {self.zero_counts}")
        if not all(math.isfinite(h) for h in self.home_rad):
            raise ValueError("home angles must be finite")

    def angles(self, counts: tuple[int, ...] | np.ndarray) -> np.ndarray:
        """(theta1A, theta1B, theta1C, theta2C) in radians."""
        c = np.asarray(counts, dtype=float)
        d = np.mod(c - np.asarray(self.zero_counts) + COUNTS_PER_REV / 2, COUNTS_PER_REV) - COUNTS_PER_REV / 2
        return np.asarray(self.home_rad) + np.asarray(self.sign) * d * (2 * math.pi / COUNTS_PER_REV)

    def counts(self, angles: np.ndarray) -> tuple[int, int, int, int]:
        """The counts a perfect encoder shows at these angles (quantised): the simulator's face."""
        a = np.asarray(angles, dtype=float)
        steps = np.rint((a - np.asarray(self.home_rad)) * np.asarray(self.sign) / (2 * math.pi / COUNTS_PER_REV))
        c = np.mod(np.asarray(self.zero_counts) + steps, COUNTS_PER_REV).astype(int)
        return (int(c[0]), int(c[1]), int(c[2]), int(c[3]))
