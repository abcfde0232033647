"""The qspm image for the container tests, built in the background from the start of the
session (conftest.py starts it once the container tests are collected), so that its few
minutes of compilation overlap the other tests instead of adding to them."""

from __future__ import annotations

import shutil
import subprocess
import tempfile

from tests.conftest import REPO

_build: subprocess.Popen | None = None
_log = None


def start_build() -> None:
    global _build, _log
    if _build is not None or shutil.which("docker") is None:
        return
    _log = tempfile.TemporaryFile(mode="w+")
    _build = subprocess.Popen([str(REPO / "docker" / "build.sh")], stdout=subprocess.PIPE, stderr=_log, text=True)


def image(timeout: float = 1500) -> str:
    """The built image's tag (waits for the build); AssertionError with the build's log if it failed."""
    start_build()
    assert _build is not None, "no docker"
    out, _ = _build.communicate(timeout=timeout)
    if _build.returncode != 0:
        _log.seek(0)
        raise AssertionError("docker/build.sh failed:\n" + _log.read()[-3000:])
    return out.strip().splitlines()[-1]


def wait_built(timeout: float = 1500) -> None:
    """Block until a background build has ended (whatever its outcome: image() reports it).
    The modules whose stacks and ptys run on deadlines wait here: under the build's load
    (compilation, layer export) an ordinary-priority 200 Hz encoder feed can go quiet long
    enough for the motors' watchdog to stop a test's reset."""
    if _build is not None and _build.poll() is None:
        try:
            _build.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            pass  # image() will say so


def stop() -> None:
    """At the session's end: a build nobody waited for (the container tests did not run) is stopped."""
    if _build is not None and _build.poll() is None:
        _build.terminate()
        try:
            _build.wait(timeout=10)
        except subprocess.TimeoutExpired:
            _build.kill()
