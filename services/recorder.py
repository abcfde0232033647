"""Recorder service: every qspm/** sample into an MCAP file (the paper's logging node).

Messages are stored as JSON (decoded from MessagePack when that is how they came), one
channel per key, so the file opens in Foxglove as it is; `qspm record csv` (qspm/recordings.py)
turns it into one CSV per key for figures and spreadsheets. The chunk being filled is written
out at least every FLUSH_S (or on reaching the writer's chunk size), so a recorder killed
leaves a file whose chunks up to the last second are whole: `qspm record csv` reads it, and
`qspm record recover` rewrites it with its index.
"""

from __future__ import annotations

import json
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path

import msgspec
import zenoh

from schemas.messages import JSON, mime_of
from services.config import StackConfig
from services.keys import Keys
from services.log import EventLog
from services.runtime import serve_node, service_main

SCHEMA = json.dumps({"type": "object"}).encode()
FLUSH_S = 1.0  # the longest a message waits in memory before its chunk is written (and the most a kill loses)


def to_json_bytes(payload: bytes, mime: str) -> bytes:
    if mime == JSON:
        return payload
    try:
        return msgspec.json.encode(msgspec.msgpack.decode(payload))
    except (msgspec.DecodeError, TypeError, ValueError):
        return msgspec.json.encode({"raw_hex": payload.hex(), "encoding": mime})


class RecorderNode:
    """Every qspm/** sample, queued by the Zenoh callback and written to the MCAP file by
    run(); what is still queued at stop is written before the file is closed."""

    def __init__(self, cfg: StackConfig, session: zenoh.Session, out: Path, log: EventLog) -> None:
        from mcap.writer import Writer

        self.out, self.log = out, log
        self.inbox: queue.Queue = queue.Queue(maxsize=100_000)
        self.dropped = 0
        out.parent.mkdir(parents=True, exist_ok=True)
        self.fh = open(out, "wb")  # noqa: SIM115 - closed in close()
        self.writer = Writer(self.fh)
        self.writer.start(profile="", library="qspm-recorder")
        self.schema_id = self.writer.register_schema(name="qspm", encoding="jsonschema", data=SCHEMA)
        self.channels: dict[str, int] = {}
        self.sub = session.declare_subscriber(Keys(cfg.dev).all, self.on_sample)

    def on_sample(self, sample: zenoh.Sample) -> None:
        try:
            self.inbox.put_nowait(
                (str(sample.key_expr), sample.payload.to_bytes(), mime_of(sample.encoding), time.time_ns())
            )
        except queue.Full:
            self.dropped += 1

    def run(self, stop: threading.Event, announce: Callable[[], None]) -> None:
        announce()
        flushed = time.monotonic()
        while not stop.is_set() or not self.inbox.empty():
            try:
                self._write(*self.inbox.get(timeout=0.1))
            except queue.Empty:
                pass
            if time.monotonic() - flushed >= FLUSH_S:
                # The chunk so far goes to the file whole: a recorder killed loses at most this.
                self.writer.flush()
                flushed = time.monotonic()

    def _write(self, key: str, payload: bytes, mime: str, t: int) -> None:
        if key not in self.channels:
            self.channels[key] = self.writer.register_channel(
                topic=key, message_encoding="json", schema_id=self.schema_id
            )
        self.writer.add_message(self.channels[key], log_time=t, data=to_json_bytes(payload, mime), publish_time=t)

    def close(self) -> None:
        self.sub.undeclare()
        while not self.inbox.empty():  # what came before the subscriber went: kept
            self._write(*self.inbox.get_nowait())
        self.writer.finish()
        self.fh.close()
        self.log("recorded", file=str(self.out), channels=len(self.channels), dropped=self.dropped)


def serve(cfg: StackConfig, out: Path, log: EventLog):
    return serve_node(lambda session: RecorderNode(cfg, session, out, log))


def main(argv: list[str] | None = None) -> int:
    return service_main(
        "recorder",
        __doc__.splitlines()[0],
        lambda cfg, args, log: serve(cfg, Path(args.out), log),
        argv,
        extra_args=lambda ap: ap.add_argument("--out", default="qspm-session.mcap", help="MCAP file to write"),
    )


if __name__ == "__main__":
    raise SystemExit(main())
