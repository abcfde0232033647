"""Shared fixtures: the default geometry, its checker and its 1-degree aspect.

The aspect cache for tests lives in <repo>/.cache/test (git-ignored), so the 1-degree build
happens once per machine, and CLI subprocesses share it through QSPM_CACHE_DIR.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drivers.realtime import expected as realtime_expected
from planner.aspect import load_or_build
from planner.geometry import load_geometry
from planner.paper import Q_C_DEG, TABLE1_DEG  # noqa: F401 - re-exported for the tests
from planner.validity import ValidityChecker

REPO = Path(__file__).resolve().parents[1]
TEST_CACHE = REPO / ".cache" / "test"
os.environ["QSPM_CACHE_DIR"] = str(TEST_CACHE)
# Only its control thread may change a motor controller: under the suite (and in every service
# it starts) a write from any other thread raises (services/motor_controller.py CHECK_OWNER).
os.environ["QSPM_CHECK_OWNER"] = "1"

# Found by a seeded search: the handle shaft cuts through proximal link C by about 13 mm.
KNOWN_COLLIDING_DEG = np.array([-1.2, -34.6, -20.4])


@pytest.fixture(scope="session")
def geometry():
    return load_geometry()


@pytest.fixture(scope="session")
def checker(geometry):
    return ValidityChecker(geometry)


@pytest.fixture(scope="session")
def kin(checker):
    return checker.kin


@pytest.fixture(scope="session")
def aspect(checker):
    a, _ = load_or_build(checker)
    return a


@pytest.fixture(scope="session")
def planner(checker, aspect):
    """One warmed-up planner (compiled kernels, fields) shared by the planning tests: it keeps
    no state between calls, which test_concurrency checks."""
    from planner.api import Planner

    p = Planner(checker, aspect)
    p.warm_up()
    return p


def run_cli(*args: str, stdin: str | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    """Run the real `qspm` entry point in a subprocess."""
    env = dict(os.environ, QSPM_CACHE_DIR=str(TEST_CACHE))
    return subprocess.run(
        [sys.executable, "-m", "qspm", "--quiet", *args],
        input=stdin,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        cwd=REPO,
    )


# Modules that run stacks or pseudo-terminals on deadlines (watchdogs, answer timeouts): they
# run after the others; where the motion path cannot run real-time (drivers/realtime.py),
# only once the container image's background build is over (under the build's load an
# ordinary-priority encoder feed can go quiet for longer than the motors' watchdog allows;
# a real-time one cannot be starved by it).
DEADLINE_MODULES = (
    "tests/drivers/test_drivers.py",
    "tests/services/test_config.py",
    "tests/services/test_security.py",
    "tests/services/test_services.py",
    "tests/services/test_supervision.py",
)


def _module_of(item) -> str:
    return item.nodeid.split("::", 1)[0]


def pytest_collection_modifyitems(session, config, items):
    """The container tests run last, and their image starts building now, in the background;
    the deadline-bound modules run just before them (after the build where needed: wait_for_the_image)."""
    fresh = [it for it in items if _module_of(it) == "tests/system/test_fresh_clone.py"]
    if fresh and not config.option.collectonly:
        from tests.system import fresh_clone

        fresh_clone.start()  # in the background from now; its test runs last
        items[:] = [it for it in items if it not in fresh] + fresh
    docker = [it for it in items if _module_of(it) == "tests/system/test_docker.py"]
    if not docker:
        return
    timed = sorted(
        (it for it in items if _module_of(it) in DEADLINE_MODULES),
        key=lambda it: DEADLINE_MODULES.index(_module_of(it)),
    )
    rest = [
        it
        for it in items
        if _module_of(it) not in (*DEADLINE_MODULES, "tests/system/test_docker.py", "tests/system/test_fresh_clone.py")
    ]
    items[:] = rest + timed + docker + fresh
    from tests.system.test_docker import REASON

    if REASON is None and not config.option.collectonly:
        from tests.system import docker_image

        docker_image.start_build()


def pytest_sessionfinish(session, exitstatus):
    import sys

    for helper in ("tests.system.docker_image", "tests.system.fresh_clone"):
        if helper in sys.modules:
            sys.modules[helper].stop()


@pytest.fixture(scope="module", autouse=True)
def wait_for_the_image(request):
    """A deadline-bound module starts once the container image's background build is over,
    unless the motion path runs real-time (then the build cannot starve it)."""
    if (
        request.node.nodeid.split("::", 1)[0] in DEADLINE_MODULES
        and "tests.system.docker_image" in sys.modules
        and not realtime_expected()
    ):
        sys.modules["tests.system.docker_image"].wait_built()
    yield
