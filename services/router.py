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

An optional flood guard at the edge: `--reset-rate HZ` limits reset requests per client
session at the router's ingress (zenoh's downsampling interceptor). Off by default: zenoh's
limiter keeps a minimum interval (no burst), so it drops, unanswered, a client's retry that
follows a quick refusal; admission is the orchestrator's (services/admission.py: a token
bucket per client, every refusal answered). A lab may still turn the guard on against a
client it does not trust (a rate far above any legitimate client's). Its drops are counted
from the same trace log: `rate_limited` lines (principal, key, the first at once, then a
count per second).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import threading
import time
from pathlib import Path

import zenoh

from drivers.realtime import raise_priority
from schemas.fields import FieldError
from services.access import ACL_FILE
from services.log import EventLog
from services.runtime import tls_settings
from services.signals import stop_on_signals

ACL_TARGET = "zenoh::net::routing::interceptor::access_control"
DOWNSAMPLING_TARGET = "zenoh::net::routing::interceptor::downsampling"
# Reset puts per second and client session let through by the optional guard (0: off, the
# default). Zenoh's limiter keeps a minimum interval (no burst allowance): at HZ, a client's
# second reset within 1/HZ s of its first is dropped without an answer.
RESET_RATE_HZ = 0.0
RESET_KEYS = "qspm/*/reset"
# 'New ingress downsampler on transport unicast Transport Unicast { zid: <zid>, ... }' (once per client session)
DOWNSAMPLER = re.compile(r"New ingress downsampler on transport unicast .*?zid: (?P<zid>[0-9a-f]+)")
# 'Message dropped by the downsampling interceptor: Push(qspm/qspm1/reset) from:south:0:client/134d093f:3'
RATE_DROPPED = re.compile(
    r"dropped by the downsampling interceptor: \w+\((?P<key>[^)]*)\) from:\S*?/(?P<zid>[0-9a-f]+)"
)
ANSI = re.compile(r"\x1b\[[0-9;]*m")
# "<zid> on Interface(lo)+CertCommonName(observer-bob)+... is unauthorized to Put (ingress) on qspm/qspm1/reset"
DENIED = re.compile(
    r"(?P<zid>[0-9a-f]+) on (?P<subject>\S+) is unauthorized to (?P<action>.+?) \((?P<flow>ingress|egress)\)"
    r" on (?P<key>\S+)"
)
# later ones, from the permission cache: "Using cached result: <zid> is unauthorized to Put on qspm/qspm1/reset"
DENIED_CACHED = re.compile(r"cached result: (?P<zid>[0-9a-f]+) is unauthorized to (?P<action>.+?) on (?P<key>\S+)")
PRINCIPAL = re.compile(r"(?:CertCommonName|Username)\(([^)]*)\)")
PRINCIPAL_TLS = re.compile(r'auth_identifier: (?:Tls|Quic)\(Some\("([^"]+)"\)\)')  # a link's certificate common name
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


def router_config(
    path: str | None,
    listen: list[str],
    connect: list[str],
    certs: Path | None = None,
    reset_rate_hz: float = RESET_RATE_HZ,
) -> zenoh.Config:
    """The router's config: the file (or zenoh's defaults), in router mode, plus endpoints;
    the reset rate limit (unless the file has its own `downsampling`, or the rate is 0);
    with `certs`, mutual TLS and the access control there."""
    c = zenoh.Config.from_file(path) if path else zenoh.Config()
    c.insert_json5("mode", json.dumps("router"))
    if listen:
        c.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        c.insert_json5("connect/endpoints", json.dumps(connect))
    check_reset_rate(reset_rate_hz)
    if reset_rate_hz > 0 and json.loads(c.get_json("downsampling") or "null") in (None, []):
        c.insert_json5("downsampling", json.dumps([reset_rate_rule(reset_rate_hz)]))
    if certs is not None:
        settings = tls_settings(certs, "qspm-router", listen=True)
        settings |= {
            "connect_certificate": settings["listen_certificate"],
            "connect_private_key": settings["listen_private_key"],
        }
        for key, value in settings.items():  # a router it connects to (a peer router) sees qspm-router
            c.insert_json5(f"transport/link/tls/{key}", json.dumps(value))
        try:
            acl = (certs / ACL_FILE).read_text()
        except OSError as exc:
            raise ValueError(f"cannot read {certs / ACL_FILE}: {exc.strerror} (qspm certs init writes it)") from None
        c.insert_json5("access_control", acl)
    return c


def short_zid(zid: str) -> str:
    """A zid as zenoh's face names show it: its four most significant bytes, in hex with no
    leading zeros (zenoh's ShortZenohIdProto)."""
    v = int(zid, 16)
    size = max(1, (v.bit_length() + 7) // 8)
    return format(v >> (8 * max(0, size - 4)), "x")


def check_reset_rate(hz: float) -> None:
    """ValueError unless `hz` is a rate a router can keep (0: no limit)."""
    if not math.isfinite(hz) or hz < 0:
        raise ValueError(f"--reset-rate must be a rate >= 0 per second (0: no limit), got {hz}")


def reset_rate_rule(hz: float) -> dict:
    """Zenoh's downsampling rule for reset puts: at most `hz` per second from each client
    session, counted at the router's ingress (per transport, so one client's burst does not
    use up another's)."""
    return {
        "id": "reset-rate",
        "flows": ["ingress"],
        "messages": ["put"],
        "rules": [{"key_expr": RESET_KEYS, "freq": hz}],
    }


class ZenohTrace:
    """Zenoh's access-control and downsampling trace, read from this process's stdout (where
    zenoh writes its log), as `denied` and `rate_limited` events: principal, action, key; a
    count per second after the first of each kind."""

    def __init__(self, log: EventLog, period_s: float = 1.0, reset_rate_hz: float = 0.0) -> None:
        self.log, self.period_s, self.reset_rate_hz = log, period_s, reset_rate_hz
        self.principal_of: dict[str, str] = {}  # zid -> principal (the cached reports name only the zid)
        self.session_of: dict[str, str] = {}  # short_zid (what a drop report names) -> principal
        self.pending: dict[tuple[str, str, str, str], int] = {}  # (event, principal, action, key) -> count
        self.seen: set[tuple[str, str, str, str]] = set()
        self.caching: dict[str, tuple[str, set[str]]] = {}  # thread -> (key being cached, actions evaluated)

    def start(self) -> None:
        """Route fd 1 (zenoh's log) through a pipe to a reader thread; keep Python's stdout."""
        read_fd, write_fd = os.pipe()
        keep = os.dup(1)
        os.dup2(write_fd, 1)
        os.close(write_fd)
        sys.stdout = os.fdopen(keep, "w", buffering=1)
        zenoh.init_log_from_env_or(f"error,{ACL_TARGET}=trace,{DOWNSAMPLING_TARGET}=trace")
        threading.Thread(target=self._read, args=(os.fdopen(read_fd, "r", errors="replace"),), daemon=True).start()
        threading.Thread(target=self._flush_every_period, daemon=True).start()

    def feed(self, line: str) -> None:
        """One line of zenoh's log."""
        if "downsampl" in line:
            self._downsampling(line)  # (its message text carries no colour codes: no ANSI pass, one per drop)
            return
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
        self._count("denied", principal, m["action"], m["key"], zid=m["zid"])

    def _downsampling(self, line: str) -> None:
        """A client session's rate limiter set up (its zid and principal), or a drop by it."""
        m = RATE_DROPPED.search(line)
        if m is not None:
            zid = m["zid"]
            self._count("rate_limited", self.session_of.get(zid, f"zid {zid}"), "put", m["key"], zid=zid)
            return
        line = ANSI.sub("", line)  # a session's set-up: once per client
        d = DOWNSAMPLER.search(line)
        if d is not None:
            cn = PRINCIPAL_TLS.search(line)
            self.session_of[short_zid(d["zid"])] = (
                cn.group(1) if cn else self.principal_of.get(d["zid"], f"zid {d['zid']}")
            )

    def _count(self, event: str, principal: str, action: str, key: str, zid: str) -> None:
        """The first of each kind logged at once; the rest counted for the next flush."""
        what = (event, principal, action, key)
        if what in self.seen:
            self.pending[what] = self.pending.get(what, 0) + 1
            return
        self.seen.add(what)
        self.log(event, principal=principal, action=action, key=key, zid=zid, **self._detail(event))

    def _detail(self, event: str) -> dict:
        if event == "denied":
            return {"code": "ACCESS_DENIED"}
        return {"code": "RATE_LIMITED", "limit_per_s": self.reset_rate_hz}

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
        for (event, principal, action, key), n in list(self.pending.items()):
            self.log(
                event,
                principal=principal,
                action=action,
                key=key,
                count=n,
                period_s=self.period_s,
                **self._detail(event),
            )
        self.pending.clear()

    def _read(self, stream) -> None:
        for line in stream:
            self.feed(line)

    def _flush_every_period(self) -> None:
        while True:
            time.sleep(self.period_s)
            self.flush()


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="qspm-router", description=__doc__.splitlines()[0])
    ap.add_argument("-c", "--config", metavar="FILE", help="zenohd-format JSON5 config (default: zenoh's defaults)")
    ap.add_argument("-l", "--listen", action="append", default=[], metavar="ENDPOINT", help="e.g. tcp/0.0.0.0:7447")
    ap.add_argument(
        "-e", "--connect", action="append", default=[], metavar="ENDPOINT", help="another router to peer with"
    )
    ap.add_argument("--certs", metavar="DIR", help="mutual TLS and access control from DIR (qspm certs init)")
    ap.add_argument(
        "--reset-rate",
        type=float,
        default=RESET_RATE_HZ,
        metavar="HZ",
        help="a flood guard: reset requests per second let through from each client session, dropped "
        "unanswered beyond (default 0: off; admission is the orchestrator's, which answers every "
        "refusal; a downsampling section in the file replaces this)",
    )
    return ap


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    log = EventLog("router")
    certs = Path(args.certs) if args.certs else None
    try:
        cfg = router_config(args.config, args.listen, args.connect, certs, args.reset_rate)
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
        log(
            "insecure",
            warning="INSECURE: no TLS, no authentication, no access control on "
            f"{plain or listening or 'the default endpoints'}: anyone who reaches it can move the device",
        )
    limits = json.loads(cfg.get_json("downsampling") or "null") or []
    rate = next((r["freq"] for d in limits for r in d.get("rules", []) if r.get("key_expr") == RESET_KEYS), 0.0)
    if certs is not None or limits:
        ZenohTrace(log, reset_rate_hz=rate).start()
    stop = threading.Event()
    stop_on_signals(stop)
    # The router carries e-stops: real-time, for the Zenoh threads the session starts (the
    # trace reader above keeps the ordinary priority).
    log("priority", **raise_priority("router"))
    try:
        session = zenoh.open(cfg)
    except zenoh.ZError as exc:  # e.g. the listen port is in use
        log("open_error", file=args.config, error=zenoh_error(exc))
        return 2
    try:
        log(
            "ready",
            zid=str(session.zid()),
            config=args.config,
            listen=listening,
            tls=certs is not None,
            reset_rate_per_s=rate,
            access_control=str(certs / ACL_FILE) if certs else None,
        )
        stop.wait()
    finally:
        session.close()
        log("stopped")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
