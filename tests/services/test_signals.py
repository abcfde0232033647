"""SIGTERM and SIGINT always stop a process's main loop (services.signals)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

# Many stops in one process, each by a SIGTERM that lands at a random moment of a busy
# stop.wait(0) loop (the main thread runs inside the event's lock much of the time): with a
# handler calling stop.set() itself, some land while that thread holds the lock, and the
# process hangs there for good.
TRIALS = textwrap.dedent(
    """
    import os, random, signal, sys, threading
    sys.path.insert(0, {root!r})
    {install}
    rng = random.Random(7)
    for trial in range({n}):
        stop = threading.Event()
        install(stop)
        threading.Timer(rng.uniform(0.0, 0.003), os.kill, (os.getpid(), signal.SIGTERM)).start()
        while not stop.wait(0):
            pass
    print("stopped", {n}, flush=True)
    """
)
FIXED = "from services.signals import stop_on_signals as install"
NAIVE = "install = lambda stop: signal.signal(signal.SIGTERM, lambda *_: stop.set())"


def _run(install: str, n: int, timeout: float) -> subprocess.CompletedProcess | None:
    from pathlib import Path

    root = str(Path(__file__).resolve().parents[2])
    code = TRIALS.format(root=root, install=install, n=n)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate(timeout=10)
        return None
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


@pytest.mark.timeout(120)
def test_every_sigterm_stops_the_loop():
    done = _run(FIXED, n=400, timeout=60)
    assert done is not None, "a SIGTERM was lost or deadlocked the handler"
    assert done.returncode == 0 and "stopped 400" in done.stdout, done.stderr


@pytest.mark.timeout(120)
def test_the_harness_catches_the_naive_handler():
    """The same trials with stop.set() in the handler hang (so the test above can fail):
    within its first ten trials in five runs, so 5 s is ample."""
    assert _run(NAIVE, n=400, timeout=5) is None
