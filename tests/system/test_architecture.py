"""The packages' layering, read from the sources: which package may import which, the drive
stack's layers, and tooling kept out of the runtime."""

from __future__ import annotations

import ast
import subprocess
import sys

import pytest

from tests.conftest import REPO

PACKAGES = ("schemas", "planner", "drivers", "motion", "services", "qspm")
# Each package and the project packages it may import (schemas is the bottom: names, wire
# messages, the config field reader; qspm, the command line and tooling, is the top).
MAY_IMPORT = {
    "schemas": {"schemas"},
    "planner": {"schemas", "planner"},
    "drivers": {"schemas", "planner", "drivers"},
    "motion": {"schemas", "planner", "drivers", "motion"},
    "services": {"schemas", "planner", "drivers", "motion", "services"},
    "qspm": set(PACKAGES),
}
TOOLING = ("qspm.bench", "qspm.fuzz", "qspm.harness", "qspm.recordings", "matplotlib", "plotly")


def _imports(path) -> set[str]:
    """Every module a file imports, at any depth (lazy imports inside functions too)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            out.add(node.module)
            out |= {f"{node.module}.{a.name}" for a in node.names}
    return out


def _files(package: str):
    return sorted((REPO / package).rglob("*.py"))


@pytest.mark.parametrize("package", PACKAGES)
def test_each_package_imports_only_the_layers_below_it(package):
    wrong = {
        f"{f.relative_to(REPO)}: {m}"
        for f in _files(package)
        for m in _imports(f)
        if m.split(".")[0] in PACKAGES and m.split(".")[0] not in MAY_IMPORT[package]
    }
    assert not wrong, sorted(wrong)


def test_the_runtime_packages_never_import_tooling():
    wrong = {
        f"{f.relative_to(REPO)}: {m}"
        for package in ("schemas", "planner", "drivers", "motion", "services")
        for f in _files(package)
        for m in _imports(f)
        if m.startswith(TOOLING)
    }
    assert not wrong, sorted(wrong)


def test_the_drive_stack_is_layered():
    """The register map is data, the drive model has no I/O, and what only simulates or
    predicts the drives (the twin, the motor service's curve prediction) imports neither the
    Modbus link nor the joint-level motor interface."""
    io = ("drivers.modbus_link", "drivers.motors", "pymodbus")
    pure = ("drivers/sc040b.py", "drivers/drive_model.py", "drivers/sim/twin.py", "drivers/sim/hand.py")
    for rel in (*pure, *(str(f.relative_to(REPO)) for f in _files("motion")), "drivers/bus_ops.py"):
        bad = {m for m in _imports(REPO / rel) if m.startswith(io)}
        assert not bad, (rel, bad)
    link = {".".join(m.split(".")[:2]) for m in _imports(REPO / "drivers/modbus_link.py") if m.startswith("drivers.")}
    assert link <= {"drivers.config"}, link  # the line knows no register's meaning


def test_a_service_process_loads_no_tooling():
    code = (
        "import sys\n"
        "import services.encoder_service, services.motor_service, services.planner_service\n"
        "import services.orchestrator_service, services.recorder, services.router, services.stack\n"
        f"print(sorted(m for m in sys.modules if m.startswith({TOOLING!r})))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout


PRODUCT = ("schemas", "planner", "drivers", "motion", "services", "qspm")
MODULE_LINES_MAX = 450
FUNCTION_LINES_MAX = 60
# The functions over FUNCTION_LINES_MAX lines outside planner/kernels/, each one step read top
# to bottom: the Foxglove layout (data), the aspect's wavefront build, the stack's supervised
# life, the probe's checks in order, the certifier's one compiled call and its verdict.
LONG_FUNCTIONS = {
    "services/viz_layout.py:layout",
    "planner/aspect.py:build_aspect",
    "services/stack.py:up",
    "drivers/probe.py:probe",
    "planner/certify.py:_certify",
}


def _product_files():
    return [f for package in PRODUCT for f in _files(package)]


def test_no_product_module_is_over_its_size():
    big = {
        str(f.relative_to(REPO)): n
        for f in _product_files()
        if (n := len(f.read_text().splitlines())) > MODULE_LINES_MAX
    }
    assert not big, big


def test_long_functions_are_the_named_few():
    long = set()
    for f in _product_files():
        rel = str(f.relative_to(REPO))
        if rel.startswith("planner/kernels/"):
            continue
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                if node.end_lineno - node.lineno + 1 > FUNCTION_LINES_MAX:
                    long.add(f"{rel}:{node.name}")
    assert long <= LONG_FUNCTIONS, sorted(long - LONG_FUNCTIONS)
    assert len(LONG_FUNCTIONS) <= 5


def test_the_motion_package_has_no_bus_no_threads_and_no_zenoh():
    """The stages the twin, the benches, the tests and the motor service share: pure."""
    banned = ("zenoh", "threading", "queue", "asyncio", "multiprocessing", "services", "drivers.motors")
    bad = {
        f"{f.relative_to(REPO)}: {m}"
        for f in _files("motion")
        for m in _imports(f)
        if m.split(".")[0] in banned or m.startswith(banned)
    }
    assert not bad, sorted(bad)


def test_no_service_module_writes_the_motor_controller():
    """Only the controller changes itself (its transitions); the motor service hands it
    commands and events. An assignment to `ctl.<x>` or `self.ctl.<x>` anywhere else fails."""

    def is_controller(expr) -> bool:
        return (isinstance(expr, ast.Name) and expr.id == "ctl") or (
            isinstance(expr, ast.Attribute) and expr.attr == "ctl"
        )

    wrong = []
    for f in _files("services"):
        if f.name == "motor_controller.py":
            continue
        for node in ast.walk(ast.parse(f.read_text())):
            targets = (
                node.targets
                if isinstance(node, ast.Assign)
                else [node.target]
                if isinstance(node, (ast.AugAssign, ast.AnnAssign))
                else []
            )
            for t in targets:
                for sub in ast.walk(t):
                    if isinstance(sub, ast.Attribute) and is_controller(sub.value):
                        wrong.append(f"{f.relative_to(REPO)}:{node.lineno}")
    assert not wrong, wrong
