"""Admission control for reset requests: a token bucket per client, one over all of them,
and an answer for every request refused.

A legitimate client makes bursts (a retry the instant a refusal comes back, a few resets
queued by a script): a bucket of BURST requests, refilled at RATE_PER_S, lets them through
where a minimum spacing would drop the second. A flood empties its own bucket and no other
client's. A client is the Zenoh session its request came from, as the request's source info
says (services.client sets it on every reset it puts); requests without one (a `z_put` from
the command line, another Zenoh library) share one bucket, ANONYMOUS. A source identity is
the sender's own word, so the bucket over every source (TOTAL_RATE_PER_S, TOTAL_BURST) bounds
what any number of made-up sources can push through.

Every refused request is answered `RATE_LIMITED` under its own request id, with how long to
wait; a source's answers beyond ANSWERS_PER_S a second (a flood's) are counted, not published.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass

from services.log import Throttle

RATE_PER_S = 10.0  # a client's sustained resets per second (a reset takes seconds)
BURST = 20  # and its burst
TOTAL_RATE_PER_S = 100.0  # over every client together
TOTAL_BURST = 200
ANSWERS_PER_S = 50  # RATE_LIMITED answers published per client per second; the rest counted
MAX_SOURCES = 1024  # clients remembered (the least recently seen forgotten: a full bucket again)
ANONYMOUS = "anonymous"


class TokenBucket:
    """`capacity` tokens, refilled at `rate` per second; a request takes one."""

    def __init__(self, rate: float, capacity: float, now: float) -> None:
        self.rate, self.capacity = rate, capacity
        self.tokens, self.at = float(capacity), now

    def _refill(self, now: float) -> None:
        self.tokens = min(self.capacity, self.tokens + (now - self.at) * self.rate)
        self.at = now

    def has(self, now: float) -> bool:
        self._refill(now)
        return self.tokens >= 1.0

    def take(self) -> None:
        self.tokens -= 1.0

    def wait_s(self, now: float) -> float:
        """Seconds until a token is there."""
        self._refill(now)
        return max(0.0, (1.0 - self.tokens) / self.rate)


@dataclass(frozen=True)
class Verdict:
    admitted: bool
    answer: bool = False  # refused and to be answered (within the source's answer budget)
    retry_after_s: float = 0.0


class _Source:
    __slots__ = ("bucket", "answers")

    def __init__(self, rate: float, burst: float, answers_per_s: int, now: float) -> None:
        self.bucket = TokenBucket(rate, burst, now)
        self.answers = Throttle(answers_per_s)  # its refusals answered per second


class Admission:
    """`admit(source, now)` for each request, in the order they come (one caller at a time)."""

    def __init__(
        self,
        rate_per_s: float = RATE_PER_S,
        burst: float = BURST,
        total_rate_per_s: float = TOTAL_RATE_PER_S,
        total_burst: float = TOTAL_BURST,
        answers_per_s: int = ANSWERS_PER_S,
        max_sources: int = MAX_SOURCES,
    ) -> None:
        if min(rate_per_s, burst, total_rate_per_s, total_burst) <= 0 or answers_per_s < 0 or max_sources < 1:
            raise ValueError("admission: rates and bursts must be > 0, the answer budget >= 0, at least one source")
        self.rate, self.burst, self.answers_per_s, self.max_sources = rate_per_s, burst, answers_per_s, max_sources
        self.total_rate, self.total_burst = total_rate_per_s, total_burst
        self.total: TokenBucket | None = None
        self.sources: collections.OrderedDict[str, _Source] = collections.OrderedDict()
        self.refused = 0
        self.unanswered = 0  # refusals beyond a source's answer budget

    def admit(self, source: str, now: float) -> Verdict:
        if self.total is None:
            self.total = TokenBucket(self.total_rate, self.total_burst, now)
        src = self.sources.get(source)
        if src is None:
            src = self.sources[source] = _Source(self.rate, self.burst, self.answers_per_s, now)
            if len(self.sources) > self.max_sources:
                self.sources.popitem(last=False)
        else:
            self.sources.move_to_end(source)
        if src.bucket.has(now) and self.total.has(now):
            src.bucket.take()
            self.total.take()
            return Verdict(True)
        self.refused += 1
        wait = max(src.bucket.wait_s(now), self.total.wait_s(now))
        if not src.answers.allow(now):
            self.unanswered += 1
            return Verdict(False, answer=False, retry_after_s=wait)
        return Verdict(False, answer=True, retry_after_s=wait)


def source_of(sample) -> str:
    """The Zenoh session a sample came from, by its source info (ANONYMOUS without one)."""
    info = getattr(sample, "source_info", None)
    return ANONYMOUS if info is None else str(info.source_id.zid)
