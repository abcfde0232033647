"""A fresh clone's `./run`, started in the background when the suite starts (conftest.py),
so that its minutes of installing and compiling overlap the other tests; the test at the end
of the suite (test_fresh_clone.py) waits for it and checks what it printed.

The clone is of the committed HEAD, run as a new user would: a HOME of its own (no
~/.config/qspm, no aspect cache), no numba cache, none of the suite's QSPM_* settings. Only
pip's download cache is shared, which is not the project's."""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

from qspm.cli.report import fresh_environment
from tests.conftest import REPO

PORT = 17490
_run: subprocess.Popen | None = None
_started = 0.0
_dir: Path | None = None
_out = None


def start() -> None:
    """Clone and start `./run` there, once."""
    global _run, _started, _dir, _out
    if _run is not None:
        return
    _dir = Path(tempfile.mkdtemp(prefix="qspm-fresh-"))
    clone, home = _dir / "qspm", _dir / "home"
    home.mkdir()
    subprocess.run(["git", "clone", "--quiet", str(REPO), str(clone)], check=True, timeout=120)
    _out = open(_dir / "run.log", "w+")  # noqa: SIM115 - closed in stop()
    _started = time.monotonic()
    env = fresh_environment(home, QSPM_PORT=str(PORT))
    _run = subprocess.Popen(
        ["./run"],
        cwd=clone,
        env=env,
        stdout=_out,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        start_new_session=True,
    )


def result(timeout: float = 1500) -> tuple[int, float, str]:
    """(exit code, seconds from the start of ./run to its end, what it printed)."""
    start()
    assert _run is not None and _out is not None
    try:
        _run.wait(timeout=max(1.0, timeout - (time.monotonic() - _started)))
    except subprocess.TimeoutExpired:
        stop()
    seconds = time.monotonic() - _started
    _out.seek(0)
    return _run.returncode, seconds, _out.read()


def stop() -> None:
    """At the session's end: the run (and its stack) stopped if still going, its folder removed."""
    global _run
    if _run is not None and _run.poll() is None:
        os.killpg(_run.pid, 2)
        try:
            _run.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(_run.pid, 9)
            _run.wait(timeout=10)
    if _dir is not None and _run is not None and _run.poll() is not None:
        shutil.rmtree(_dir, ignore_errors=True)
