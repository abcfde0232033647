"""`qspm up` supervises its services as compose does: a `kill -9` of any one of them, three
of them in the middle of a reset, restarts that one while the others keep running; the
device ends at rest at a valid state of A3 and the next reset completes."""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from planner.paper import Q_C_DEG
from qspm.bench.startup import children_of
from qspm.harness import Running
from services import client
from services.log import read_events
from services.stack import SERVICES
from services.warmup import is_warm
from tests.conftest import TABLE1_DEG
from tests.services.test_services import Watch

PORT = 17450
pytestmark = pytest.mark.timeout(420)


def at_rest(watch: Watch, timeout: float = 30.0) -> np.ndarray:
    """Wait until the measured joints hold still for half a second; where they are."""
    end = time.monotonic() + timeout
    last = None
    while time.monotonic() < end:
        time.sleep(0.5)
        with watch.lock:
            q = None if watch.q is None else watch.q.copy()
        if q is not None and last is not None and np.abs(q - last).max() < 1e-4:
            return q
        last = q
    raise AssertionError("the device did not come to rest")


def wait_restarted(session, keys, up_pid: int, name: str, old_pid: int, timeout: float = 90.0) -> None:
    """Until `name` runs as a new process and every service's token is up again."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        now = children_of(up_pid)
        if now.get(name, old_pid) != old_pid and set(SERVICES) <= client.alive(session, keys, timeout=0.5):
            return
        time.sleep(0.2)
    raise AssertionError(f"{name} was not restarted within {timeout} s")


def test_every_service_killed_is_restarted_and_the_device_stays_safe(checker, aspect):
    warm = is_warm()  # after qspm warm (./test runs it), no service compiles anything at start
    running = Running(PORT, start_deg=list(TABLE1_DEG[0]))
    with running as session:
        up_pid, keys = running.proc.pid, running.keys
        logs = Path(running.info["logs"])
        compiled = [f.name for f in logs.glob("*.log") if read_events(f, "compiling")]
        assert not (warm and compiled), f"services compiled at start after qspm warm: {compiled}"
        watch = Watch(session)  # the measured joints, as any observer sees them
        # the resets a service is killed in go 10-12 deg from Q_C and back (1.5-1.8 s each way:
        # the kill comes 0.5 s into the motion); Table 1's points took 4-12 s each way
        near = ([12.0, -8.0, 6.0], [-10.0, 8.0, -6.0], [8.0, 10.0, -8.0], [-8.0, -10.0, 10.0])
        targets = [np.radians(np.asarray(Q_C_DEG) + near[k % 4]).tolist() for k in range(1, 8)]
        try:
            # (service, killed while the reset moves?)
            for k, (name, mid_reset) in enumerate(
                [("recorder", False), ("encoder", False), ("planner", True), ("orchestrator", True), ("motor", True)]
            ):
                pid = children_of(up_pid)[name]
                killed = threading.Event()

                def kill_when_moving(st, pid=pid, killed=killed) -> None:
                    if st.phase == "moving" and not killed.is_set():
                        killed.set()
                        time.sleep(0.5)  # well into the motion
                        os.kill(pid, signal.SIGKILL)

                if mid_reset:
                    out = client.reset_and_wait(session, keys, targets[k], timeout=20, on_status=kill_when_moving)
                    assert killed.is_set(), (name, out.phases)
                else:
                    os.kill(pid, signal.SIGKILL)
                wait_restarted(session, keys, up_pid, name, pid)
                q = at_rest(watch)
                rep = checker.check(q, seed=aspect.seeds(q[None])[0][0])
                assert rep.valid and aspect.touches(q[None])[0], (name, np.degrees(q).round(3), rep.reasons)
                assert running.proc.poll() is None, f"qspm up stopped after {name} died"
                nxt = client.reset_and_wait(session, keys, None, timeout=60)  # the next reset (to Q_C) works
                assert nxt.ok, (name, nxt.phases, nxt.final and nxt.final.error)
        finally:
            watch.close()


def test_the_startup_bench_reports_every_process():
    """`qspm bench startup` in short (warm, one run, one replica): figures for every process."""
    from qspm.bench.startup import startup

    out = startup(port=PORT + 1, repeat=1, replicas=(1,), cold=False)
    assert out["ok"], out
    med = out["rows"]["warm_1_planner"]["median"]
    assert set(med["processes"]) == {"router", "sim", *SERVICES}
    for name, row in med["processes"].items():
        assert row["start_to_ready_s"] is not None and row["start_to_ready_s"] > 0, (name, row)
        assert 0 < row["uss_mb"] <= row["pss_mb"] <= row["rss_mb"], (name, row)
        if name in SERVICES:  # each also restarted alone, the others running
            assert row["alone_start_to_ready_s"] is not None and row["alone_start_to_ready_s"] > 0, (name, row)


def test_a_start_that_shows_no_progress_or_dies_fails_at_once_and_says_who(tmp_path):
    """While the stack starts, `qspm up` gives up on a service whose log says nothing new for
    --stall seconds (here shorter than any service's loading) and on a service that dies (a
    device file it cannot read), naming it and its last log line, and stops everything."""
    import subprocess
    import sys

    def up(*flags: str) -> subprocess.CompletedProcess:
        argv = [sys.executable, "-m", "qspm", "up", "--insecure", "--port", str(PORT + 2), *flags]
        return subprocess.run(argv, capture_output=True, text=True, timeout=120)

    stalled = up("--stall", "0.05")
    assert stalled.returncode == 1 and "shows no progress for 0.05 s (last: " in stalled.stdout, (
        stalled.stdout + stalled.stderr
    )
    bad = tmp_path / "device.toml"
    bad.write_text("[meta]\nschema_version = 1\nname = 'broken'\n")
    died = up("--device", str(bad))
    assert died.returncode == 1 and "exit code" in died.stdout, died.stdout + died.stderr
    # Whichever dies first (the device or a service), its last log line names the field.
    assert "exit code 2" in died.stdout and "config_error" in died.stdout.lower(), died.stdout
    assert "'encoders': missing" in died.stdout, died.stdout
