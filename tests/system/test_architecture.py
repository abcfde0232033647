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
TOOLING = ("qspm.bench", "qspm.fuzz", "qspm.recordings", "matplotlib", "plotly")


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
        "print(sorted(m for m in sys.modules if m.startswith(('matplotlib', 'plotly', 'qspm.bench', 'qspm.fuzz'))))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout
