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
