"""Fuzzing the running stack: hostile messages on every input key, and no motion.

Messages are made from the schemas (valid seeds of every input message, then mutated: wrong
types, extreme and non-finite numbers, huge arrays, deep nesting, unknown fields, other
versions, missing fields), from byte-level mutations of valid encodings (bit flips, cuts,
insertions) and from random bytes, each sent as MessagePack, JSON or with no encoding
header. A payload that is a valid message on a key that can move the device (reset,
state_command, move_jp, servo_jf) is not sent (it would be a legitimate command): every
payload that is sent must be refused, so any motion at all is a failure.

Checked while it runs and after: the encoder feed does not move, every service's liveliness
token stays up, each service's resident memory before and after, and a valid plan query is
answered after the campaign.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

import numpy as np
import zenoh

from qspm.fuzz.memory import RSS_SAMPLES, memory_growing, rss_all
from qspm.fuzz.messages import RATE_PER_S, STILL_DEG, messages
from schemas.messages import (
    EncodersMeasuredJs,
    ErrorInfo,
    PlanReply,
    PlanRequestMsg,
    decode,
    mime_of,
)
from services import client
from services.keys import Keys
from services.stack import SERVICES


class _Watch:
    """What the campaign's client sees while it sends: the encoder feed, lost liveliness
    tokens, and the answers to its plan queries (INTERNAL ones apart: a bug the planner
    service caught, not a refusal)."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.lock = threading.Lock()
        self.q_seen: list[np.ndarray] = []
        self.lost: list[str] = []
        self.replies = {"ok": 0, "err": 0}
        self.internal: list[str] = []
        self.subs = [
            session.declare_subscriber(keys.encoders_js, self._on_js),
            session.liveliness().declare_subscriber(keys.alive("*"), self._on_token),
        ]

    def _on_js(self, sample: zenoh.Sample) -> None:
        msg = decode(sample.payload.to_bytes(), EncodersMeasuredJs, mime_of(sample.encoding))
        with self.lock:
            self.q_seen.append(np.asarray(msg.q))

    def _on_token(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            with self.lock:
                self.lost.append(str(sample.key_expr))

    def on_reply(self, reply: zenoh.Reply) -> None:
        answer = client.plan_answer(reply.ok) if reply.ok is not None else None
        with self.lock:
            self.replies["ok" if reply.ok is not None else "err"] += 1
            if isinstance(answer, ErrorInfo) and answer.code == "INTERNAL":
                self.internal.append(answer.message)

    def latest_q(self) -> list[float]:
        with self.lock:
            return self.q_seen[-1].tolist() if self.q_seen else [-1.0, 0.3, -1.0]

    def seen(self) -> tuple[np.ndarray, list[str], dict, list[str]]:
        with self.lock:
            return np.array(self.q_seen), list(self.lost), dict(self.replies), list(self.internal)

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def _key_of(keys: Keys) -> dict[str, str]:
    return {
        "reset": keys.reset,
        "estop": keys.estop,
        "state_command": keys.state_command,
        "move_jp": keys.move_jp,
        "servo_jf": keys.servo_jf,
        "plan": keys.plan,
    }


def campaign(
    session: zenoh.Session,
    keys: Keys,
    n: int = 100_000,
    seed: int = 0,
    pids: dict[str, int] | None = None,
    rate: float = RATE_PER_S,
    progress: Callable[[int, int], None] | None = None,
    replay: bool = True,
) -> dict:
    """Send n hostile messages at `rate` per second and check what the device and the
    services did; with `replay`, send them again and check that no service's memory grew
    the second time."""
    key_of = _key_of(keys)
    watch = _Watch(session, keys)
    try:
        time.sleep(0.5)
        q0 = watch.latest_q()
        before = rss_all(pids)
        batch = messages(n, seed, q0)
        checkpoints = {len(batch) * k // RSS_SAMPLES for k in range(1, RSS_SAMPLES)}
        series = [(0, before)]  # (messages sent, RSS of every service)

        def send(t0: float, offset: int = 0) -> None:
            for i, (name, data, header) in enumerate(batch):
                if offset == 0 and i in checkpoints:
                    series.append((i, rss_all(pids)))
                if i % 100 == 0 and (ahead := t0 + i / rate - time.monotonic()) > 0:
                    time.sleep(ahead)
                kw = {} if header is None else {"encoding": header}
                if name == "plan":
                    session.get(key_of[name], watch.on_reply, payload=data, timeout=5.0, **kw)
                else:
                    session.put(key_of[name], data, **kw)
                if progress is not None and i % 1000 == 0:
                    progress(offset + i, len(batch) * (2 if replay else 1))

        t0 = time.monotonic()
        send(t0)
        sent_s = time.monotonic() - t0
        time.sleep(2.0)  # what was queued is handled; motion would show by now
        series.append((len(batch), rss_all(pids)))
        if replay:  # the same messages again: a high-water mark is reached, a leak grows again
            send(time.monotonic(), offset=len(batch))
            time.sleep(2.0)
        alive = client.alive(session, keys)
        after = rss_all(pids)
        if replay:
            series.append((2 * len(batch), after))
        probe = client.plan(session, keys, PlanRequestMsg(q0=q0), timeout=10)
        qs, lost_tokens, got, internal_errors = watch.seen()
    finally:
        watch.close()
    seen = {"qs": qs, "lost": lost_tokens, "replies": got, "internal": internal_errors, "alive": alive, "probe": probe}
    return _report(batch, seen, series, replay, sent_s, before, after)


def _report(batch: list, seen: dict, series: list, replay: bool, sent_s: float, before: dict, after: dict) -> dict:
    """The campaign's verdict: no motion, no token lost, every service alive, a valid query
    answered, no INTERNAL answer, no memory grown on the second pass."""
    qs, lost_tokens, internal_errors, alive, probe = (
        seen["qs"],
        seen["lost"],
        seen["internal"],
        seen["alive"],
        seen["probe"],
    )
    moved = float(np.degrees(np.abs(qs - qs[0]).max())) if len(qs) else math.nan
    by_key: dict[str, int] = {}
    for name, _, _ in batch:
        by_key[name] = by_key.get(name, 0) + 1
    growing = memory_growing(series[-2][1], series[-1][1]) if replay else []
    ok = (
        moved <= STILL_DEG
        and not lost_tokens
        and set(SERVICES) <= alive
        and isinstance(probe, PlanReply)
        and not internal_errors
        and not growing
    )
    return {
        "ok": bool(ok),
        "messages": len(batch),
        "replayed": replay,  # then every message was sent twice
        "by_key": by_key,
        "send_s": round(sent_s, 3),
        "rate_per_s": round(len(batch) / max(sent_s, 1e-9), 1),
        "max_joint_motion_deg": round(moved, 4),
        "encoder_samples": int(len(qs)),
        "liveliness_lost": lost_tokens,
        "alive_after": sorted(alive),
        "plan_replies": seen["replies"],
        "internal_errors": len(internal_errors),
        "internal_examples": internal_errors[:3],
        "valid_query_after": isinstance(probe, PlanReply),
        "rss_kib_before": before,
        "rss_kib_after": after,
        "rss_kib_series": [{"sent": k, **rss} for k, rss in series],  # every service, at each quarter of the campaign
        "memory_growing": growing,
    }
