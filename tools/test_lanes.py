"""The whole suite in two pytest sessions at once (./test with no arguments).

Most of the suite's time is a stack's motion in real time, which leaves the CPU idle; the
planner's, the schemas' and the drivers' tests are the opposite. So one lane runs the
modules that move a stack for long (and the container and fresh-clone tests, whose image
build and clone start in the background at its start), the other lane everything else,
side by side. The motion paths run real-time (drivers/realtime.py), so the other lane's load
does not delay them; where they cannot (not root, or QSPM_REALTIME=0), one session runs it
all, as the suite's deadline-bound modules then wait out the image build (tests/conftest.py).
A new test module lands in the first lane unless listed in SECOND. The second lane's output
is printed once it ends; the exit code is the worse of the two.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

from drivers.realtime import expected as realtime_expected

ROOT = Path(__file__).resolve().parent.parent

# Modules of the second lane: CPU-bound tests, and the stacks that are short (test_security's
# TLS lab, test_config's, test_docs's examples). Every other module runs in the first lane.
SECOND = (
    "tests/planner",
    "tests/schemas",
    "tests/drivers",
    "tests/services/test_config.py",
    "tests/services/test_motor_controller.py",
    "tests/services/test_reset_machine.py",
    "tests/services/test_scene.py",
    "tests/services/test_security.py",
    "tests/services/test_signals.py",
    "tests/services/test_smooth_and_hand_back.py",
    "tests/system/test_architecture.py",
    "tests/system/test_cli.py",
    "tests/system/test_docs.py",
)


def main(extra: list[str]) -> int:
    pytest = [sys.executable, "-m", "pytest"]
    if not realtime_expected():  # the rule tests/conftest.py waits for the image build by
        print("one lane: the stacks' motion paths cannot run real-time here", flush=True)
        return subprocess.call([*pytest, *extra], cwd=ROOT)
    missing = [p for p in SECOND if not (ROOT / p).exists()]
    if missing:
        print(f"tools/test_lanes.py: no such test path: {', '.join(missing)}", file=sys.stderr)
        return 2
    first = [*pytest, *extra, *(f"--ignore={p}" for p in SECOND), "tests"]
    second = [*pytest, *extra, "-p", "no:cacheprovider", *SECOND]
    started = time.monotonic()
    with tempfile.TemporaryFile("w+") as log:
        other = subprocess.Popen(second, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        try:
            print(f"first lane (the second's output follows it): {' '.join(first[1:])}", flush=True)
            code_first = subprocess.call(first, cwd=ROOT)
            code_second = other.wait()
        finally:
            if other.poll() is None:
                other.kill()
                other.wait()
        log.seek(0)
        print(f"\nsecond lane: {' '.join(second[1:])}", flush=True)
        sys.stdout.write(log.read())
    print(
        f"\nlanes: first exit {code_first}, second exit {code_second}, {time.monotonic() - started:.1f} s in all",
        flush=True,
    )
    return max(code_first, code_second)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
