"""The one summary of a sample of times or deviations every benchmark reports: n, p50, p99
(and the largest), rounded."""

from __future__ import annotations

import numpy as np


def percentiles(x: list[float], digits: int = 3, with_max: bool = False) -> dict:
    """n, p50 and p99 (and the largest) of a list of times, rounded; {"n": 0} when empty."""
    if not x:
        return {"n": 0}
    out = {
        "n": len(x),
        "p50": round(float(np.percentile(x, 50)), digits),
        "p99": round(float(np.percentile(x, 99)), digits),
    }
    if with_max:
        out["max"] = round(max(x), digits)
    return out
