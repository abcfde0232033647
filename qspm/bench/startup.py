"""`qspm bench startup`: how long each process of `qspm up` takes from its start to ready, and
what memory it holds once ready, warm (the caches `qspm warm` made) and cold (empty caches);
and, warm, each service restarted alone while the others run (as one container restarts).

Cold runs point numba and qspm at empty temporary cache folders (NUMBA_CACHE_DIR,
QSPM_CACHE_DIR): nothing of the user's caches is removed or rewritten. A process's start is
its kernel start time (/proc/PID/stat); its ready is the `ready` line of its log (the
simulated device's: its ports file). Memory is /proc/PID/smaps_rollup: resident (RSS),
proportional (PSS: shared pages split among their users) and unique (USS: pages no other
process maps), so replicas that share memory-mapped caches show it in USS and PSS.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from services.log import read_events

CLK_TCK = os.sysconf("SC_CLK_TCK")


def started_at(pid: int) -> float:
    """A process's start, wall-clock seconds: its start in clock ticks since boot
    (/proc/PID/stat) against the boot-time clock now (btime is whole seconds: too coarse)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    since_start = time.clock_gettime(time.CLOCK_BOOTTIME) - int(fields[19]) / CLK_TCK
    return time.time() - since_start


def memory_mb(pid: int) -> dict[str, float]:
    """RSS, PSS and USS of a process, MB."""
    kb: dict[str, int] = {}
    for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines()[1:]:
        parts = line.split()
        if len(parts) >= 2 and parts[1].isdigit():
            kb[parts[0].rstrip(":")] = int(parts[1])
    uss = kb.get("Private_Clean", 0) + kb.get("Private_Dirty", 0)
    return {
        "rss_mb": round(kb.get("Rss", 0) / 1024, 1),
        "pss_mb": round(kb.get("Pss", 0) / 1024, 1),
        "uss_mb": round(uss / 1024, 1),
    }


def ready_at(log_dir: Path, name: str) -> float | None:
    if name == "sim":
        try:
            return (log_dir / "ports.json").stat().st_mtime
        except OSError:
            return None
    events = read_events(log_dir / f"{name}.log", "ready")
    return events[-1]["ts"] if events else None


def children_of(pid: int) -> dict[str, int]:
    """The services a `qspm up` (pid) runs now, by name, read from /proc."""
    from services.stack import MODULES

    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) != pid:
                continue
            argv = (d / "cmdline").read_bytes().split(b"\0")  # only for the stack's own children
        except (OSError, IndexError, ValueError):
            continue
        for name, module in MODULES.items():
            if module.encode() in argv:
                out[name] = int(d.name)
    return out


def restart_alone(up_pid: int, log_dir: Path, name: str, timeout_s: float = 120.0) -> float | None:
    """Kill one service of a running stack and time its restart (its new process's start to
    its next `ready`): the service starting alone, the others running, as a container that
    restarts would."""
    old = children_of(up_pid).get(name)
    if old is None:
        return None
    seen = len(read_events(log_dir / f"{name}.log", "ready"))
    os.kill(old, signal.SIGKILL)
    end = time.monotonic() + timeout_s
    new = None
    while time.monotonic() < end:
        new = children_of(up_pid).get(name)
        if new not in (None, old):
            break
        time.sleep(0.05)  # (a scan of /proc is not free: the figure is the service's, not ours)
    else:
        return None
    start = started_at(new)
    while time.monotonic() < end:
        events = read_events(log_dir / f"{name}.log", "ready")
        if len(events) > seen:
            return round(events[-1]["ts"] - start, 3)
        time.sleep(0.1)
    return None


def one_stack(port: int, replicas: int, env: dict, timeout_s: float = 900.0, alone: bool = False) -> dict:
    """Start `qspm up`, wait for its ready file, read every process; with `alone`, also
    restart each service in turn and time it starting alone; stop it."""
    work = Path(tempfile.mkdtemp(prefix="qspm-startup-"))
    ready = work / "ready.json"
    argv = [
        sys.executable,
        "-m",
        "qspm",
        "--quiet",
        "up",
        "--port",
        str(port),
        "--ready-file",
        str(ready),
        "--planners",
        str(replicas),
    ]
    t0 = time.time()
    proc = subprocess.Popen(
        argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True
    )
    try:
        end = time.monotonic() + timeout_s
        while not ready.exists() and proc.poll() is None and time.monotonic() < end:
            time.sleep(0.05)
        if not ready.exists():
            proc.send_signal(signal.SIGINT)
            out = proc.communicate(timeout=60)[0]
            return {"ok": False, "error": f"qspm up did not get ready: {out[-1500:]}"}
        stack_s = time.time() - t0
        info = json.loads(ready.read_text())
        log_dir = Path(info["logs"])
        procs = {}
        for name, pid in info["pids"].items():
            start, done = started_at(pid), ready_at(log_dir, name)
            procs[name] = {"start_to_ready_s": None if done is None else round(done - start, 3), **memory_mb(pid)}
        if alone:
            from services.stack import SERVICES

            for name in SERVICES:
                procs[name]["alone_start_to_ready_s"] = restart_alone(proc.pid, log_dir, name)
        return {"ok": True, "stack_ready_s": round(stack_s, 3), "processes": procs}
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.communicate(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.communicate(timeout=10)
        shutil.rmtree(work, ignore_errors=True)


def _median_rows(runs: list[dict]) -> dict:
    """Per process and figure, the median over the runs (and the stack's)."""
    ok = [r for r in runs if r["ok"]]
    if not ok:
        return {}
    names = ok[0]["processes"].keys()
    out = {"stack_ready_s": round(statistics.median(r["stack_ready_s"] for r in ok), 3), "processes": {}}
    for n in names:
        row = {}
        for key in ok[0]["processes"][n]:
            vals = [r["processes"][n][key] for r in ok if r["processes"].get(n, {}).get(key) is not None]
            row[key] = round(statistics.median(vals), 3) if vals else None
        out["processes"][n] = row
    return out


def startup(
    port: int = 17480, repeat: int = 3, replicas: tuple[int, ...] = (1, 3), cold: bool = True, progress=None
) -> dict:
    """Warm runs (`repeat` of each replica count) and, with `cold`, one cold run of one replica.
    Certificates go to a temporary folder, so the stack runs as deployed (mutual TLS)."""
    say = progress or (lambda *_: None)
    scratch = Path(tempfile.mkdtemp(prefix="qspm-startup-"))  # certificates and cold caches, removed at the end
    base = {k: v for k, v in os.environ.items() if not k.startswith(("QSPM_", "NUMBA_CACHE_DIR"))}
    base["QSPM_CERTS"] = str(scratch / "certs")
    for k in ("QSPM_CACHE_DIR", "QSPM_GEOMETRY", "QSPM_DEVICE"):
        if k in os.environ:
            base[k] = os.environ[k]  # the caches and files the user's stack would use
    plan = [("warm", n) for n in replicas for _ in range(repeat)] + ([("cold", 1)] if cold else [])
    runs: dict[str, list[dict]] = {}
    try:
        for i, (kind, n) in enumerate(plan):
            say(i, len(plan))
            env = dict(base)
            if kind == "cold":
                env["NUMBA_CACHE_DIR"] = str(scratch / f"numba-{i}")
                env["QSPM_CACHE_DIR"] = str(scratch / f"cache-{i}")
            runs.setdefault(f"{kind}_{n}_planner{'s' if n > 1 else ''}", []).append(
                one_stack(port, n, env, alone=kind == "warm" and n == 1)
            )
    finally:
        shutil.rmtree(scratch, ignore_errors=True)  # a cold run's caches are hundreds of MB
    say(len(plan), len(plan))
    rows = {
        key: {
            "runs": len(rs),
            "failed": sum(not r["ok"] for r in rs),
            "median": _median_rows(rs),
            "errors": [r["error"] for r in rs if not r["ok"]][:2],
        }
        for key, rs in runs.items()
    }
    return {"ok": all(r["failed"] == 0 for r in rows.values()), "repeat": repeat, "rows": rows}
