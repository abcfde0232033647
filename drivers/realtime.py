"""Real-time scheduling for the processes on the motion's path, best effort.

A SCHED_FIFO thread runs ahead of every ordinary (CFS) thread on the host, whatever their
nice values or autogroups: a flood of requests, a test suite or an image build beside the
stack cannot delay a quick stop or the encoder feed by a time slice. The priority is set on
the calling thread before it starts any other (the Zenoh runtime's included), which inherit
it. The kernel's RT throttling (sched_rt_runtime_us, 95 % of each CPU by default) bounds
what a runaway real-time thread could take. It needs CAP_SYS_NICE (root, or compose
`cap_add: [SYS_NICE]`); without it the process keeps its ordinary priority and says so.
`QSPM_REALTIME=0` turns it off (for comparisons). Where real-time is not had, the
processes that have a nice value below take it instead (also needing CAP_SYS_NICE).
"""

from __future__ import annotations

import os
import sys
import time

# Higher runs first: the simulated device (it stands for hardware, which no host load slows),
# the motor service (quick stops, the control loop), the encoder feed its watchdog reads,
# the router that carries e-stops.
PRIORITY = {"sim": 60, "motor": 50, "encoder": 45, "router": 40}
NICE = {"sim": -15, "motor": -10, "encoder": -8, "router": -5}  # the fallback, in the same order
SWITCH_INTERVAL_S = 0.001


def enabled() -> bool:
    """Real-time scheduling is asked for (not turned off with QSPM_REALTIME=0)."""
    return os.environ.get("QSPM_REALTIME", "1") != "0"


def expected() -> bool:
    """Whether the processes this user starts will get real-time: asked for, and root (so
    CAP_SYS_NICE). The test suite decides by it how much load its stacks can take beside them."""
    return os.geteuid() == 0 and enabled()


def make_realtime(name: str) -> dict:
    """SCHED_FIFO at PRIORITY[name] for this thread and those it starts later. Returns what
    happened, for the process's log: {"policy": "fifo", "priority": p}, or the policy kept
    and why."""
    want = PRIORITY.get(name)
    if want is None:
        return {"policy": "other"}
    if not enabled():
        return {"policy": "other", "wanted": want, "why": "QSPM_REALTIME=0"}
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(want))
    except (OSError, AttributeError) as exc:  # no CAP_SYS_NICE (EPERM), or not Linux
        return {"policy": "other", "wanted": want, "why": getattr(exc, "strerror", None) or str(exc)}
    # A thread holding the GIL in Python code gives it up this soon once another asks (5 ms by
    # default): a callback on the motion's path waits at most this for a lower-priority thread.
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    return {"policy": "fifo", "priority": want, "switch_interval_ms": SWITCH_INTERVAL_S * 1e3}


def raise_priority(name: str) -> dict:
    """Real-time for a process PRIORITY lists, else its NICE value, best effort. Returns what
    it got, for the process's log ({} for a process on neither list)."""
    rt = make_realtime(name)
    want = NICE.get(name)
    if rt["policy"] == "fifo" or want is None:
        return rt if name in PRIORITY else {}
    try:
        return {"nice": os.nice(want - os.nice(0)), **rt}
    except OSError as exc:
        return {"nice": os.nice(0), "wanted_nice": want, "error": exc.strerror, **rt}


def freeze_heap() -> int:
    """Put everything alive now (imports, loaded data, compiled kernels' wrappers) out of
    the cyclic garbage collector's reach, once a process has started: a full collection
    walks every tracked object (tens of thousands in the motor service) holding the GIL, so
    an e-stop arriving then would wait for it. After gc.freeze() a collection walks only
    what was allocated since. What
    was garbage is collected first; objects frozen now and freed later are freed by their
    reference counts as ever, only cycles among them would stay. Returns how many objects
    were frozen."""
    import gc

    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


def log_gc_pauses(log, threshold_ms: float = 5.0) -> None:
    """Log every garbage collection of this process longer than threshold_ms (event
    "gc_pause": its duration, generation and objects collected): a collection holds the GIL,
    so in a real-time process it is a pause of every thread, an e-stop's included."""
    import gc

    started: list[float] = []

    def on_gc(phase: str, info: dict) -> None:
        if phase == "start":
            started[:] = [time.perf_counter()]
        elif started:
            ms = (time.perf_counter() - started[0]) * 1e3
            if ms > threshold_ms:
                log("gc_pause", ms=round(ms, 2), generation=info["generation"], collected=info["collected"])

    gc.callbacks.append(on_gc)
