"""Zenoh router: a zenoh-python session in router mode, configured by a zenohd-format JSON5 file.

The container deployment runs it as its own container (docker/zenohd.json5), so a lab can
swap in the official `zenohd` with the same file. `qspm up` opens the same kind of session
in-process. The file is read as zenohd reads it; `--listen` / `--connect` add endpoints
(e.g. a lab router connecting to the device's router). A file that does not parse is a
one-line error naming it, and exit code 2.
"""

from __future__ import annotations

import argparse
import json
import re
import signal
import threading

import zenoh

from services.log import EventLog


def zenoh_error(exc: BaseException) -> str:
    """zenoh's multi-line error as one line: where (line:column), what, without the Rust
    source location."""
    text = str(exc)
    where = re.search(r"-->\s*(\d+:\d+)", text)
    what = re.search(r"=\s*(.+?)(?: at /\S+\.rs:\d+\.?)?$", text, re.M)
    if where and what:
        return f"line:column {where.group(1)}: {what.group(1).strip()}"
    return re.sub(r"\s+at /\S+\.rs:\d+\.?", "", " ".join(text.split())) or type(exc).__name__


def router_config(path: str | None, listen: list[str], connect: list[str]) -> zenoh.Config:
    """The router's config: the file (or zenoh's defaults), in router mode, plus endpoints."""
    c = zenoh.Config.from_file(path) if path else zenoh.Config()
    c.insert_json5("mode", json.dumps("router"))
    if listen:
        c.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        c.insert_json5("connect/endpoints", json.dumps(connect))
    return c


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="qspm-router", description=__doc__.splitlines()[0])
    ap.add_argument("-c", "--config", metavar="FILE", help="zenohd-format JSON5 config (default: zenoh's defaults)")
    ap.add_argument("-l", "--listen", action="append", default=[], metavar="ENDPOINT", help="e.g. tcp/0.0.0.0:7447")
    ap.add_argument("-e", "--connect", action="append", default=[], metavar="ENDPOINT", help="another router to peer with")
    args = ap.parse_args(argv)
    log = EventLog("router")
    try:
        cfg = router_config(args.config, args.listen, args.connect)
    except (zenoh.ZError, OSError, ValueError) as exc:
        log("config_error", file=args.config, error=zenoh_error(exc))
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        session = zenoh.open(cfg)
    except zenoh.ZError as exc:  # e.g. the listen port is in use
        log("open_error", file=args.config, error=zenoh_error(exc))
        return 2
    try:
        log("ready", zid=str(session.zid()), config=args.config)
        stop.wait()
    finally:
        session.close()
        log("stopped")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
