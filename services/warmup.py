"""Everything the processes would otherwise make at their start, made once, in one process.

numba compiles a kernel the first time it runs and keeps the machine code on disk; the aspect
grid and the planner's fields are cached on disk too. Left to the services, a fresh install
compiles the same kernels in five processes at once, one of them at real-time priority, and
none is ready in time. `qspm warm` (which `./run` calls) does all of it here, in order, with
progress, and writes a stamp of the sources it compiled; a service that starts without a
matching stamp says `compiling` in its log before it compiles, and goes on.

The stamp lives beside numba's own cache (the kernels' `__pycache__`, or NUMBA_CACHE_DIR):
a new clone has neither, so it can never claim a cache that is not there.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STAMP_NAME = "qspm-warm.json"

# (description, completed, total) while a step runs; total None when it cannot be told.
Progress = Callable[[str, int, int | None], None]


@dataclass(frozen=True)
class Step:
    """One thing made ahead of the services: what it is, and which processes use it."""

    name: str
    label: str
    users: tuple[str, ...]


STEPS = (
    Step("aspect", "aspect A3 grid", ("planner", "motor")),
    Step("planner", "planner and certifier kernels", ("planner", "motor")),
    Step("fields", "planner fields (time, geodesic, part graph)", ("planner",)),
    Step("prediction", "motor curve prediction", ("motor",)),
    Step("simulator", "simulated device's encoder face", ("sim",)),
    Step("poses", "encoder service's poses", ("encoder",)),
)
KERNEL_STEPS = tuple(s for s in STEPS if s.name != "aspect")  # what the stamp covers


def kernel_sources() -> list[Path]:
    """Every source the compiled kernels are made from or call into: the planner and drivers
    packages whole (a constant a kernel reads may live outside the kernels' folder), the motion
    model (its prediction is compiled), and the encoder service's compiled poses."""
    files = [f for pkg in ("planner", "drivers", "motion") for f in sorted((ROOT / pkg).rglob("*.py"))]
    return files + [ROOT / "services" / "encoder_service.py", Path(__file__)]


def sources_digest() -> str:
    """What the compiled code depends on: the sources, numba's and Python's versions, the machine."""
    h = hashlib.sha256()
    for part in (metadata.version("numba"), sys.version, platform.machine(), os.environ.get("NUMBA_CACHE_DIR", "")):
        h.update(part.encode() + b"\0")
    for f in kernel_sources():
        h.update(str(f.relative_to(ROOT)).encode() + b"\0" + f.read_bytes())
    return h.hexdigest()


def stamp_path() -> Path:
    """Beside numba's cache: NUMBA_CACHE_DIR, else the kernels' own __pycache__."""
    explicit = os.environ.get("NUMBA_CACHE_DIR")
    return Path(explicit) / STAMP_NAME if explicit else ROOT / "planner" / "kernels" / "__pycache__" / STAMP_NAME


def read_stamp() -> dict:
    try:
        return json.loads(stamp_path().read_text())
    except (OSError, ValueError):
        return {}


def is_warm() -> bool:
    """Every kernel was compiled from the sources as they are now."""
    return read_stamp().get("digest") == sources_digest()


def _write_stamp(stamp: dict) -> Path | None:
    path = stamp_path()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps(stamp, indent=1))
        tmp.replace(path)
        return path
    except OSError:  # a read-only install: the kernels are still cached (numba's own locator)
        return None


def _data_files(geometry) -> list[str]:
    """The cache entries a warm stack needs: the geometry's aspect grids and the arrays
    derived from them (planner/derived.py; those are named by grid content, so all are listed)."""
    from planner.aspect import cache_dir

    root = cache_dir()
    grids = [f.name for f in root.glob(f"aspect-{geometry.sha256[:16]}-*") if f.is_file()]
    derived = [f"derived/{d.name}" for d in (root / "derived").glob("*-*") if d.is_dir() and not d.name.startswith(".")]
    return sorted(grids + derived)


def compile_bytecode() -> None:
    """The project's own modules byte-compiled, so that no process compiles them from source
    at every start (pip compiles the installed packages, not an editable project; and
    PYTHONDONTWRITEBYTECODE, where set, stops Python writing them itself). Up-to-date files
    are skipped, so this is quick when nothing changed."""
    import compileall

    for package in ("planner", "drivers", "motion", "schemas", "services", "qspm"):
        try:
            compileall.compile_dir(ROOT / package, quiet=2, workers=1)
        except OSError:  # a read-only install: Python reads the source, as before
            pass


def warm(checker, progress: Progress | None = None, force: bool = False) -> dict:
    """Make every step that is not made yet. Returns what was done: per step its seconds
    (or "cached"), whether anything compiled, and the stamp's path. With the stamp matching
    the sources and this geometry's cache files all present, nothing is loaded at all."""
    from planner.aspect import cache_dir, cache_path, load_or_build

    say = progress or (lambda *_: None)
    t0 = time.perf_counter()
    compile_bytecode()
    digest, stamp, sha = sources_digest(), read_stamp(), checker.geometry.sha256
    kernels_warm = not force and stamp.get("digest") == digest
    made = stamp.get("data", {}).get(sha) if kernels_warm else None
    if made and all((cache_dir() / name).exists() for name in made):
        say("done (nothing to make)", len(STEPS), len(STEPS))
        return {
            "steps": {s.name: "cached" for s in STEPS},
            "compiled": False,
            "seconds": round(time.perf_counter() - t0, 3),
            "stamp": str(stamp_path()),
        }
    report: dict = {"steps": {}, "compiled": not kernels_warm}

    def aspect_progress(wave: int, evaluated: int, valid: int) -> None:
        say(f"building {STEPS[0].label}: wavefront {wave}, {evaluated:,} cells checked, {valid:,} in A3", 0, len(STEPS))

    import planner.kernels  # noqa: F401 - its stale-cache check runs here, before the side process starts

    # The steps that need no aspect compile in a second process meanwhile (two cores, two
    # compilers); they write other kernels' cache files than this process does.
    side = None if kernels_warm or not Path(checker.geometry.source).is_file() else _start_side(checker.geometry.source)
    say(f"{'loading' if cache_path(checker.geometry).exists() else 'building'} {STEPS[0].label}", 0, len(STEPS))
    t = time.perf_counter()
    aspect, built = load_or_build(checker, progress=aspect_progress)
    report["steps"]["aspect"] = round(time.perf_counter() - t, 3) if built else "cached"
    _run_steps(_makers(checker, aspect), side is not None, kernels_warm, say, report["steps"])
    if side is not None:
        say("waiting for the second process (motor, simulator, encoder kernels)", len(STEPS) - 1, len(STEPS))
        report["steps"].update(_finish_side(side))
    say("done", len(STEPS), len(STEPS))
    report["seconds"] = round(time.perf_counter() - t0, 3)
    data = dict(stamp.get("data", {})) if kernels_warm else {}
    data[sha] = _data_files(checker.geometry)
    seconds = report["steps"] if not kernels_warm else stamp.get("seconds", {})
    written = _write_stamp({"digest": digest, "made": time.time(), "seconds": seconds, "data": data})
    report["stamp"] = None if written is None else str(written)
    return report


def _run_steps(makers: dict, beside_started: bool, kernels_warm: bool, say, steps: dict) -> None:
    """This process's kernel steps in order (those of the second process, if it runs, left
    to it), each timed into `steps`."""
    for i, step in enumerate(KERNEL_STEPS, start=1):
        if beside_started and step.name in SIDE_STEPS:
            continue
        beside = beside_started and i == 1
        say(
            f"{'loading' if kernels_warm else 'compiling'} {step.label}"
            + (
                f" (and {', '.join(s.label for s in KERNEL_STEPS if s.name in SIDE_STEPS)} beside it)" if beside else ""
            ),
            i,
            len(STEPS),
        )
        t = time.perf_counter()
        makers[step.name]()
        steps[step.name] = round(time.perf_counter() - t, 3)


SIDE_STEPS = ("prediction", "simulator", "poses")  # no aspect needed: compiled beside the others


def _start_side(geometry_source: str):
    import subprocess

    argv = [sys.executable, "-m", "services.warmup", "--side", geometry_source]
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish_side(proc) -> dict[str, float]:
    out, err = proc.communicate(timeout=1800)
    if proc.returncode != 0:
        raise RuntimeError(f"qspm warm's second process failed ({proc.returncode}): {err.strip()[-2000:]}")
    return json.loads(out.strip().splitlines()[-1])


def _side_main(geometry_source: str) -> int:
    """The second process: the steps that need no aspect, timed, as one JSON line."""
    from planner.geometry import load_geometry
    from planner.validity import ValidityChecker

    makers = _makers(ValidityChecker(load_geometry(geometry_source)), None)
    seconds = {}
    for name in SIDE_STEPS:
        t = time.perf_counter()
        makers[name]()
        seconds[name] = round(time.perf_counter() - t, 3)
    print(json.dumps(seconds), flush=True)
    return 0


def _makers(checker, aspect) -> dict[str, Callable[[], None]]:
    """Each kernel step as the process that uses it would run it, so the signatures compiled
    are exactly the ones it calls."""

    planners: list = []  # one Planner for both of its steps

    def planner() -> object:
        if not planners:
            from planner.api import Planner

            planners.append(Planner(checker, aspect))
        return planners[0]

    def planner_kernels() -> None:
        import numpy as np

        p = planner()
        p.compile_kernels()
        _ = p.certifier.tube_quotients  # the motor service's tube bounds (made once per grid)
        # and the tube's certification, which the motor service loads at start (its own
        # specialisations of the kernels: a first start after warm compiled them for 44 s)
        p.certifier.compile(p.home + np.radians([2.0, -2.0, 2.0]), p.home, tube=True)

    def fields() -> None:
        planner().warm_up()
        planner().deep.warm_up()  # the planner service's tube planning (Planner.deep)

    def prediction() -> None:
        from drivers.config import load_device
        from motion.model import Motion
        from motion.prediction import compile_prediction

        compile_prediction(Motion.of(load_device()))  # (the compiled signatures do not depend on the device)

    def simulator() -> None:
        from drivers.sim.twin import compile_passive

        compile_passive(checker.geometry)

    def poses() -> None:
        from services.encoder_service import compile_poses

        compile_poses(checker.geometry)

    return {
        "planner": planner_kernels,
        "fields": fields,
        "prediction": prediction,
        "simulator": simulator,
        "poses": poses,
    }


@contextmanager
def compiling(log, service: str) -> Iterator[None]:
    """Around a service's loading: when the kernels are not warm, say so in its log first
    (`compiling`, which kernels), and how long it took after; the service goes on either way."""
    if is_warm():
        yield
        return
    steps = [s.label for s in KERNEL_STEPS if service in s.users]
    log("compiling", kernels=steps, why=f"no qspm warm stamp for these sources at {stamp_path()} (run: qspm warm)")
    t0 = time.perf_counter()
    yield
    log("compiled", kernels=steps, seconds=round(time.perf_counter() - t0, 3))


if __name__ == "__main__":  # the second process of warm()
    if len(sys.argv) != 3 or sys.argv[1] != "--side":
        raise SystemExit("usage: python -m services.warmup --side GEOMETRY_FILE (qspm warm starts it)")
    raise SystemExit(_side_main(sys.argv[2]))
