"""Zenoh router: a zenoh-python session in router mode, configured by a zenohd-format JSON5 file.

The container deployment runs it as its own container (docker/zenohd.json5), so a lab can
swap in the official `zenohd` with the same file. `qspm up` opens the same kind of session
in-process. The file is read as zenohd reads it; `--listen` / `--connect` add endpoints
(e.g. a lab router connecting to the device's router). A file that does not parse is a
one-line error naming it, and exit code 2.

`--certs DIR` (what `qspm certs init` wrote) makes every endpoint TLS with mutual
authentication (a client without a certificate from the lab CA cannot connect) and loads
DIR/access_control.json5: deny by default, allow per role (services/access.py). Zenoh drops a
denied message silently and reports it only in its trace log; the router turns those reports
into `denied` log lines naming the principal (the certificate's common name), what it tried
and on which key, the first of each kind at once and then a count per second, so a flood of
hostile puts cannot flood the log. Without `--certs`, it logs loudly that it is insecure.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import sys
import threading
import time
from pathlib import Path

import zenoh

from schemas.fields import FieldError
from services.access import ACL_FILE
from services.log import EventLog
from services.runtime import tls_settings

ACL_TARGET = "zenoh::net::routing::interceptor::access_control"
ANSI = re.compile(r"\x1b\[[0-9;]*m")
# "<zid> on Interface(lo)+CertCommonName(observer-bob)+... is unauthorized to Put (ingress) on qspm/qspm1/reset"
DENIED = re.compile(r"(?P<zid>[0-9a-f]+) on (?P<subject>\S+) is unauthorized to (?P<action>.+?) \((?P<flow>ingress|egress)\)"
                    r" on (?P<key>\S+)")  # fmt: skip
# later ones, from the permission cache: "Using cached result: <zid> is unauthorized to Put on qspm/qspm1/reset"
DENIED_CACHED = re.compile(r"cached result: (?P<zid>[0-9a-f]+) is unauthorized to (?P<action>.+?) on (?P<key>\S+)")
PRINCIPAL = re.compile(r"(?:CertCommonName|Username)\(([^)]*)\)")
# When a key expression is declared, zenoh evaluates every action on it once, in a row, to
# cache the answers ("caching permissions for `K` ..."): those lines are not attempts.
CACHING = re.compile(r"ThreadId\((?P<thread>\d+)\).*caching permissions for `(?P<key>[^`]*)`")
THREAD = re.compile(r"ThreadId\((\d+)\)")


def zenoh_error(exc: BaseException) -> str:
    """zenoh's multi-line error as one line: where (line:column), what, without the Rust
    source location."""
    text = str(exc)
    where = re.search(r"-->\s*(\d+:\d+)", text)
    what = re.search(r"=\s*(.+?)(?: at /\S+\.rs:\d+\.?)?$", text, re.M)
    if where and what:
        return f"line:column {where.group(1)}: {what.group(1).strip()}"
    return re.sub(r"\s+at /\S+\.rs:\d+\.?", "", " ".join(text.split())) or type(exc).__name__


def router_config(path: str | None, listen: list[str], connect: list[str], certs: Path | None = None) -> zenoh.Config:
    """The router's config: the file (or zenoh's defaults), in router mode, plus endpoints;
    with `certs`, mutual TLS and the access control there."""
    c = zenoh.Config.from_file(path) if path else zenoh.Config()
    c.insert_json5("mode", json.dumps("router"))
    if listen:
        c.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        c.insert_json5("connect/endpoints", json.dumps(connect))
    if certs is not None:
        settings = tls_settings(certs, "qspm-router", listen=True)
        settings |= {"connect_certificate": settings["listen_certificate"], "connect_private_key": settings["listen_private_key"]}
        for key, value in settings.items():  # a router it connects to (a peer router) sees qspm-router
            c.insert_json5(f"transport/link/tls/{key}", json.dumps(value))
        try:
            acl = (certs / ACL_FILE).read_text()
        except OSError as exc:
            raise ValueError(f"cannot read {certs / ACL_FILE}: {exc.strerror} (qspm certs init writes it)") from None
        c.insert_json5("access_control", acl)
    return c


class DenialLog:
    """Zenoh's access-control trace, read from this process's stdout (where zenoh writes its
    log), as `denied` events: principal, action, key; a count per second after the first."""

    def __init__(self, log: EventLog, period_s: float = 1.0) -> None:
        self.log, self.period_s = log, period_s
        self.principal_of: dict[str, str] = {}  # zid -> principal (the cached reports name only the zid)
        self.pending: dict[tuple[str, str, str], int] = {}
        self.seen: set[tuple[str, str, str]] = set()
        self.caching: dict[str, tuple[str, set[str]]] = {}  # thread -> (key being cached, actions evaluated)

    def start(self) -> None:
        """Route fd 1 (zenoh's log) through a pipe to a reader thread; keep Python's stdout."""
        read_fd, write_fd = os.pipe()
        keep = os.dup(1)
        os.dup2(write_fd, 1)
        os.close(write_fd)
        sys.stdout = os.fdopen(keep, "w", buffering=1)
        zenoh.init_log_from_env_or(f"error,{ACL_TARGET}=trace")
        threading.Thread(target=self._read, args=(os.fdopen(read_fd, "r", errors="replace"),), daemon=True).start()
        threading.Thread(target=self._flush_every_period, daemon=True).start()

    def feed(self, line: str) -> None:
        """One line of zenoh's log."""
        if "caching permissions" in line:
            c = CACHING.search(ANSI.sub("", line))
            if c:
                self.caching[c["thread"]] = (c["key"], set())
            return
        if "unauthorized" not in line:
            return
        line = ANSI.sub("", line)
        m = DENIED.search(line)
        if m and self._is_cache_evaluation(line, m):
            return
        if m:
            found = PRINCIPAL.search(m["subject"])
            principal = found.group(1) if found else m["subject"]
            self.principal_of[m["zid"]] = principal
            flow = m["flow"]
        else:
            m = DENIED_CACHED.search(line)
            if not m:
                return
            principal, flow = self.principal_of.get(m["zid"], f"zid {m['zid']}"), "ingress"
        if flow != "ingress":  # what the router does not forward to a face: routine, not an attempt
            return
        what = (principal, m["action"], m["key"])
        if what not in self.seen:
            self.seen.add(what)
            self.log("denied", principal=principal, action=m["action"], key=m["key"], code="ACCESS_DENIED", zid=m["zid"])
        else:
            self.pending[what] = self.pending.get(what, 0) + 1

    def _is_cache_evaluation(self, line: str, m: re.Match) -> bool:
        """Whether a report is one of the evaluations that fill the cache for a key just declared
        (the same thread, the same key, each action once)."""
        t = THREAD.search(line)
        thread = t.group(1) if t else ""
        key, actions = self.caching.get(thread, ("", set()))
        if m["key"] != key or m["action"] in actions:
            self.caching.pop(thread, None)
            return False
        actions.add(m["action"])
        return True

    def flush(self) -> None:
        for (principal, action, key), n in list(self.pending.items()):
            self.log("denied", principal=principal, action=action, key=key, code="ACCESS_DENIED", count=n,
                     period_s=self.period_s)  # fmt: skip
        self.pending.clear()

    def _read(self, stream) -> None:
        for line in stream:
            self.feed(line)

    def _flush_every_period(self) -> None:
        while True:
            time.sleep(self.period_s)
            self.flush()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="qspm-router", description=__doc__.splitlines()[0])
    ap.add_argument("-c", "--config", metavar="FILE", help="zenohd-format JSON5 config (default: zenoh's defaults)")
    ap.add_argument("-l", "--listen", action="append", default=[], metavar="ENDPOINT", help="e.g. tcp/0.0.0.0:7447")
    ap.add_argument("-e", "--connect", action="append", default=[], metavar="ENDPOINT", help="another router to peer with")
    ap.add_argument("--certs", metavar="DIR", help="mutual TLS and access control from DIR (qspm certs init)")
    args = ap.parse_args(argv)
    log = EventLog("router")
    certs = Path(args.certs) if args.certs else None
    try:
        cfg = router_config(args.config, args.listen, args.connect, certs)
    except (zenoh.ZError, OSError, ValueError) as exc:
        log("config_error", file=args.config, error=zenoh_error(exc))
        return 2
    except FieldError as exc:  # a missing certificate
        log("config_error", file=args.config, error=str(exc))
        return 2
    listening = json.loads(cfg.get_json("listen/endpoints"))
    listening = listening.get("router", []) if isinstance(listening, dict) else listening or []
    plain = [e for e in listening if not str(e).startswith("tls/")]
    if certs is None or plain:
        log("insecure", warning="INSECURE: no TLS, no authentication, no access control on "
            f"{plain or listening or 'the default endpoints'}: anyone who reaches it can move the device")  # fmt: skip
    if certs is not None:
        DenialLog(log).start()
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        session = zenoh.open(cfg)
    except zenoh.ZError as exc:  # e.g. the listen port is in use
        log("open_error", file=args.config, error=zenoh_error(exc))
        return 2
    try:
        log("ready", zid=str(session.zid()), config=args.config, listen=listening, tls=certs is not None,
            access_control=str(certs / ACL_FILE) if certs else None)  # fmt: skip
        stop.wait()
    finally:
        session.close()
        log("stopped")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
