"""The README's first command on a fresh clone, from nothing: `./run` installs, warms,
starts the stack, resets the device and stops, the first time (tests/system/fresh_clone.py runs it
in the background from the start of the suite)."""

from __future__ import annotations

import json
import shutil

import pytest

from tests.system import fresh_clone

pytestmark = [
    pytest.mark.timeout(1600),
    pytest.mark.skipif(shutil.which("git") is None, reason="needs git to clone the repository"),
]


def test_run_on_a_fresh_clone_works_the_first_time():
    code, seconds, out = fresh_clone.result()
    print(f"fresh clone ./run: exit {code} in {seconds:.0f} s")
    assert code == 0, out[-4000:]
    assert "qspm warm: compiled" in out, out[-4000:]  # it really started cold
    compiling = [line for line in out.splitlines() if line.startswith("qspm up: ") and ": compiling" in line]
    assert not compiling, compiling  # after qspm warm, no service compiles at start
    reset = json.loads(next(line for line in out.splitlines()[::-1] if line.startswith('{"ok"')))
    assert reset["ok"] and reset["phases"][-1] == "done", reset
    assert max(abs(e) for e in reset["final_error_deg"]) < 0.5, reset
