"""CPU priority of the processes on the motion's path: the simulated device (it stands for
hardware, which no host load slows), the encoder feed and the motor loop.

Linux with autogroup scheduling (kernel.sched_autogroup_enabled = 1, as on this machine)
puts each session in a group of its own, and `qspm up` starts every service in its own
session. The scheduler then shares the CPU between the groups by each group's nice value,
and a process's own nice value only orders the threads inside its group: nice alone gave
the motor service nothing against a flooded orchestrator (a 10 000-request burst stalled
the simulated drives' answers for 170 ms). So both are set. Lower values need
CAP_SYS_NICE (root, or compose `cap_add`); without it the call says so and changes nothing.
"""

from __future__ import annotations

import os
from pathlib import Path

AUTOGROUP = Path("/proc/self/autogroup")


def raise_cpu_priority(nice: int) -> dict:
    """This process's nice value and its autogroup's, best effort: what it got, for the log."""
    out: dict = {}
    try:
        out["nice"] = os.nice(nice - os.nice(0))
    except OSError as exc:
        out.update(nice=os.nice(0), wanted=nice, error=exc.strerror)
    if AUTOGROUP.exists():  # "/autogroup-N nice K"
        try:
            AUTOGROUP.write_text(f"{nice}\n")
            out["autogroup_nice"] = int(AUTOGROUP.read_text().split()[-1])
        except (OSError, ValueError) as exc:
            out["autogroup_error"] = getattr(exc, "strerror", None) or str(exc)
    return out
