"""What every `qspm` command shares: structured errors, degree helpers, output, the lazily
built geometry context, and progress displays on stderr."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from typing import Any

import numpy as np

from planner.geometry import GeometryError, load_geometry

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2


class CliError(Exception):
    """An expected failure reported to the user as a structured error."""

    def __init__(self, code: str, message: str, exit_code: int = EXIT_BAD_INPUT) -> None:
        super().__init__(message)
        self.code = code
        self.message = message
        self.exit_code = exit_code


def need_bench_extra(what: str) -> None:
    """Figures need the `bench` extra (matplotlib, plotly), which the services never load."""
    import importlib.util

    missing = [m for m in ("matplotlib", "plotly") if importlib.util.find_spec(m) is None]
    if missing:
        raise CliError("MISSING_EXTRA", f"{what} needs {', '.join(missing)}: pip install 'qspm[bench]'", EXIT_FAILED)


class Parser(argparse.ArgumentParser):
    """argparse that raises a CliError instead of printing usage and exiting."""

    def error(self, message: str) -> None:
        raise CliError("INVALID_REQUEST", f"{self.prog}: {message}")


def deg(x: np.ndarray | float) -> Any:
    """Degrees rounded to 6 decimals, as plain floats. Numbers of 1e15 and more have no
    fractional digits left to round, and rounding them can overflow to infinity (which JSON
    cannot carry): they are left as they are."""
    d = np.asarray(np.degrees(x), dtype=float)
    out = d.copy()
    small = np.abs(d) < 1e15
    out[small] = np.round(d[small], 6)
    return out.tolist()


def finite_triple(values: Sequence[float], what: str) -> np.ndarray:
    arr = np.asarray(values, dtype=float)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise CliError("INVALID_REQUEST", f"{what} needs three finite numbers, got {list(values)}")
    return arr


def emit(args: argparse.Namespace, payload: dict, text: str) -> None:
    if args.json:
        print(json.dumps(payload))
    else:
        print(text)


# ----- shared context -------------------------------------------------------------------
class Context:
    """Lazily built kinematics/checker/aspect for one geometry (no global state)."""

    def __init__(self, geometry_path: str | None, quiet: bool) -> None:
        self.geometry_path = geometry_path
        try:
            self.geometry = load_geometry(geometry_path)
        except GeometryError as exc:
            raise CliError("GEOMETRY_ERROR", str(exc)) from None
        self.quiet = quiet
        self._checker = None
        self._aspect = None

    @property
    def checker(self):
        if self._checker is None:
            from planner.validity import ValidityChecker

            self._checker = ValidityChecker(self.geometry)
        return self._checker

    @property
    def kin(self):
        return self.checker.kin

    def aspect(self, rebuild: bool = False, resolution: float | None = None):
        if self._aspect is None or rebuild:
            from planner.aspect import load_or_build

            with BuildProgress(self.quiet) as progress:
                self._aspect, self.aspect_built = load_or_build(self.checker, resolution, rebuild, progress.update)
        return self._aspect


class StderrProgress:
    """A transient rich progress display on stderr; nothing when quiet or not a terminal."""

    def __init__(self, quiet: bool, description: str, bar: bool) -> None:
        self.quiet = quiet or not sys.stderr.isatty()
        self.description, self.bar = description, bar
        self._progress = None

    def __enter__(self):
        if not self.quiet:
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                SpinnerColumn,
                TextColumn,
                TimeElapsedColumn,
            )

            cols = (
                (BarColumn(), MofNCompleteColumn()) if self.bar else (SpinnerColumn(), TextColumn("{task.description}"))
            )
            self._progress = Progress(*cols, TimeElapsedColumn(), console=Console(stderr=True), transient=True)
            self._progress.start()
            self._task = self._progress.add_task(self.description, total=None)
        return self

    def show(self, **fields) -> None:
        if self._progress is not None:
            self._progress.update(self._task, **fields)

    def __exit__(self, *exc: object) -> None:
        if self._progress is not None:
            self._progress.stop()


class BuildProgress(StderrProgress):
    """While the aspect is flood-filled: wavefront and cell counts."""

    def __init__(self, quiet: bool) -> None:
        super().__init__(quiet, "building aspect A3", bar=False)

    def update(self, wave: int, evaluated: int, valid: int) -> None:
        self.show(description=f"building aspect A3: wavefront {wave}, {evaluated:,} cells checked, {valid:,} in A3")


class BenchProgress(StderrProgress):
    """While a benchmark runs: queries done of all."""

    def __init__(self, quiet: bool) -> None:
        super().__init__(quiet, "queries", bar=True)

    def update(self, done: int, total: int) -> None:
        self.show(completed=done, total=total)


def add_json(sp: argparse.ArgumentParser) -> None:
    sp.add_argument("--json", action="store_true", help="machine-readable JSON on stdout")
