"""The encoder feed as the motor service receives it: a distribution of inter-arrival times.

A fixed histogram (BIN_S wide bins up to SPAN_S, one bin beyond) and the exact largest gap:
one array increment per reading, so the Zenoh callback that records it stays constant-time
and allocation-free, and a summary (p50, p99, p99.99, max) costs the same after an hour as
after a second. The service logs the summary periodically; `qspm bench soak` reads it.
"""

from __future__ import annotations

import math

import numpy as np

BIN_S = 1e-4  # 0.1 ms: p99.99 of a 200 Hz feed is told apart at this resolution
SPAN_S = 0.5  # gaps beyond this fall in the last bin (the exact largest is kept beside)
QUANTILES = {"p50": 0.5, "p99": 0.99, "p99_99": 0.9999}
GAP_LOG_S = 0.025  # a reading this long after the previous one is logged on its own (the feed is 200 Hz)
SUMMARY_EVERY_S = 5.0  # how often the distribution is logged


class FeedTiming:
    """Inter-arrival times of one feed: `arrived(now)` per reading, `summary()` when asked."""

    def __init__(self) -> None:
        self.counts = np.zeros(int(round(SPAN_S / BIN_S)) + 1, dtype=np.int64)
        self.last: float | None = None
        self.max_s = 0.0

    def arrived(self, now: float) -> float:
        """Record a reading that arrived at `now` (monotonic s); its gap to the previous one
        (0.0 for the first)."""
        last, self.last = self.last, now
        if last is None:
            return 0.0
        gap = now - last
        self.counts[min(int(gap / BIN_S), len(self.counts) - 1)] += 1
        if gap > self.max_s:
            self.max_s = gap
        return gap

    def restart(self) -> None:
        """A new distribution from the next reading on (the service is ready: what came
        while it started, a full collection's pause included, is not the feed it serves)."""
        self.counts[:] = 0
        self.last, self.max_s = None, 0.0

    def summary(self, over_ms: tuple[float, ...] = (25.0, 60.0)) -> dict:
        """Count, the quantiles (upper bin edges, ms), the largest gap (exact, ms) and how many
        gaps exceeded each of `over_ms`."""
        counts = self.counts.copy()  # (a reading may be recorded meanwhile: one count either way)
        n = int(counts.sum())
        out: dict = {"n": n, "max_ms": round(self.max_s * 1e3, 2)}
        cum = np.cumsum(counts)
        for name, q in QUANTILES.items():
            k = int(np.searchsorted(cum, math.ceil(q * n))) if n else 0
            out[name + "_ms"] = round(min((k + 1) * BIN_S, self.max_s) * 1e3, 2) if n else None
        for ms in over_ms:
            out[f"over_{ms:g}ms"] = int(counts[int(ms * 1e-3 / BIN_S) :].sum())
        return out


class FeedLog:
    """A service's feed in its log: each reading recorded (`arrived`, from the callback), a
    line for each late one saying where it was held up, the distribution every
    SUMMARY_EVERY_S (`tick`, from the service's own loop) and at the end."""

    def __init__(self, log, clock) -> None:
        self.log, self.clock = log, clock
        self.timing = FeedTiming()
        self.next_summary = clock() + SUMMARY_EVERY_S

    def arrived(self, now: float, stamp: float, seq: int, state: str) -> None:
        gap = self.timing.arrived(now)
        if gap > GAP_LOG_S:
            # Held up by the encoder service (its stamp late too) or on the way here (stamp ->
            # this callback; the same host's monotonic clock). Rare: a line from the callback.
            transit = round((now - stamp) * 1e3, 1)
            self.log("encoder_gap", gap_ms=round(gap * 1e3, 1), transit_ms=transit, seq=seq, state=state)

    def tick(self) -> None:
        if (now := self.clock()) >= self.next_summary:
            self.next_summary = now + SUMMARY_EVERY_S
            self.summary()

    def summary(self) -> None:
        self.log("feed_timing", **self.timing.summary())
