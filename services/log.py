"""Structured logs: one JSON object per line on stderr, per event.

Every service logs its lifecycle (start, ready, stop), what it was asked and what it did
(reset phases with their request id, mode changes, faults, e-stops) and every refused
message with its error code, so a log can be read by people and by tools alike.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path
from typing import Any, TextIO


class EventLog:
    def __init__(self, service: str, stream: TextIO | None = None) -> None:
        self.service = service
        self.stream = stream
        self._lock = threading.Lock()

    def __call__(self, event: str, **fields: Any) -> None:
        line = json.dumps({"ts": round(time.time(), 6), "service": self.service, "event": event, **fields}, default=str)
        with self._lock:
            stream = self.stream or sys.stderr
            stream.write(line + "\n")
            stream.flush()


class Throttle:
    """At most `per_s` events a second get through (a flood must not flood the log or the
    network); the rest are counted in `suppressed`."""

    def __init__(self, per_s: int) -> None:
        self.per_s = per_s
        self.window_start = -1.0
        self.in_window = 0
        self.suppressed = 0

    def allow(self, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        if now - self.window_start >= 1.0:
            self.window_start, self.in_window = now, 0
        self.in_window += 1
        if self.in_window <= self.per_s:
            return True
        self.suppressed += 1
        return False


def read_events(path: Path, event: str) -> list[dict]:
    """One service log's events of one kind, in order (lines that are not JSON, e.g. a
    library's own messages, are skipped): what benchmarks read the services' timing from."""
    out = []
    for line in path.read_text(errors="replace").splitlines():
        if f'"{event}"' in line:
            try:
                ev = json.loads(line)
            except ValueError:
                continue
            if ev.get("event") == event:
                out.append(ev)
    return out


def wait_event(path: Path, event: str, seen: int, timeout: float = 2.0) -> dict | None:
    """The first `event` after the `seen` already in the log, once it is written (or None)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        events = read_events(path, event)
        if len(events) > seen:
            return events[seen]
        time.sleep(0.002)
    return None
