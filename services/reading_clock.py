"""When each encoder reading was taken, from the board's own sequence numbers."""

from __future__ import annotations

import collections


class ReadingClock:
    """When each encoder reading was taken, on this host's clock, from the board's own
    sequence numbers: the board samples on its timer at `period`, so a reading n periods after
    another was taken n periods later, however late it arrives. Arrival minus n periods, at
    its smallest over the last `window_s`, is the least-delayed reading's offset; each
    reading is stamped at that offset plus its own n periods, never later than its arrival.
    A reading delivered late after a stall (frames in a burst) is then compared with the
    predicted curve at the instant it was taken, not when it came. A restart of the board or
    of the encoder service (the sequence going back, or jumping more than `reset_after_s`)
    starts the estimate again from that reading's arrival."""

    def __init__(self, period: float, window_s: float = 2.0, reset_after_s: float = 1.0) -> None:
        self.period, self.window_s, self.reset_after_s = period, window_s, reset_after_s
        self.last_seq: int | None = None
        self.n = 0
        # (arrival, offset) of the window's readings, offsets increasing: its front is the minimum
        self.offsets: collections.deque[tuple[float, float]] = collections.deque()

    def stamp(self, seq: int, arrived: float) -> float:
        step = None if self.last_seq is None else seq - self.last_seq
        if step is None or step <= 0 or step * self.period > self.reset_after_s:
            self.n, self.offsets = 0, collections.deque()
        else:
            self.n += step
        self.last_seq = seq
        offset = arrived - self.n * self.period
        while self.offsets and self.offsets[-1][1] >= offset:  # a sliding minimum: a smaller offset wins from now on
            self.offsets.pop()
        self.offsets.append((arrived, offset))
        while self.offsets[0][0] < arrived - self.window_s:
            self.offsets.popleft()
        return min(arrived, self.offsets[0][1] + self.n * self.period)
