"""One leader among replicas of a service, by Zenoh liveliness: the live candidate with the
smallest key leads.

Each replica declares a token `{prefix}/{zid}` and follows the others' tokens (a liveliness
subscriber, after one liveliness get for those already there). A replica that dies or is cut
off loses its token (at once for a crash, after the lease for a freeze), and the next one
leads. Two replicas starting within milliseconds of each other may both lead until each sees
the other's token; a network partition gives each side its own leader, as any lease-based
scheme without a quorum does.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import zenoh


class Leadership:
    def __init__(self, session: zenoh.Session, prefix: str, on_change: Callable[[bool], None] | None = None) -> None:
        self.me = f"{prefix}/{session.zid()}"
        self._on_change = on_change
        self._lock = threading.Lock()
        self._live: set[str] = set()
        self._was = False
        self._sub = session.liveliness().declare_subscriber(f"{prefix}/*", self._on_token)
        for reply in session.liveliness().get(f"{prefix}/*", timeout=1.0):
            if reply.ok is not None:
                self._add(str(reply.ok.key_expr))
        self._add(self.me)  # the own token's PUT may come later; it counts from now
        self._token = session.liveliness().declare_token(self.me)
        self._changed()

    def _add(self, key: str) -> None:
        with self._lock:
            self._live.add(key)

    def _on_token(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self._lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self._live.discard(key)
            else:
                self._live.add(key)
        self._changed()

    def _changed(self) -> None:
        now = self.leading()
        with self._lock:
            changed, self._was = now != self._was, now
        if changed and self._on_change is not None:
            self._on_change(now)

    def leading(self) -> bool:
        with self._lock:
            return min(self._live) == self.me

    def others(self) -> list[str]:
        with self._lock:
            return sorted(self._live - {self.me})

    def close(self) -> None:
        self._token.undeclare()
        self._sub.undeclare()
