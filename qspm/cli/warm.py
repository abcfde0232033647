"""`qspm warm`: every numba kernel and cached field the processes use, made now, with progress."""

from __future__ import annotations

import argparse
import sys

from qspm.cli.common import EXIT_OK, Context, add_json, emit


class StepProgress:
    """A rich progress bar over the warm-up's steps on a terminal; elsewhere (a log, CI) one
    plain line per step, so a slow step still shows what it is doing."""

    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet
        self.tty = sys.stderr.isatty()
        self._progress = None
        self._last = ""

    def __enter__(self) -> StepProgress:
        if not self.quiet and self.tty:
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                SpinnerColumn,
                TextColumn,
                TimeElapsedColumn,
            )

            self._progress = Progress(
                SpinnerColumn(),
                TextColumn("{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                console=Console(stderr=True),
                transient=True,
            )
            self._progress.start()
            self._task = self._progress.add_task("qspm warm", total=None)
        return self

    def update(self, description: str, done: int, total: int | None) -> None:
        if self._progress is not None:
            self._progress.update(self._task, description=description, completed=done, total=total)
        elif not self.quiet:
            step = description.split(":")[0]  # the aspect's wavefront counts change often: its step once
            if step != self._last:
                self._last = step
                print(f"qspm warm [{done}/{total}]: {step}", file=sys.stderr, flush=True)

    def __exit__(self, *exc: object) -> None:
        if self._progress is not None:
            self._progress.stop()


def cmd_warm(ctx: Context, args: argparse.Namespace) -> int:
    from services.warmup import warm

    with StepProgress(ctx.quiet) as progress:
        report = warm(ctx.checker, progress.update, force=args.force)
    report["ok"] = True
    steps = ", ".join(f"{k} {v if v == 'cached' else f'{v} s'}" for k, v in report["steps"].items())
    word = (
        "compiled"
        if report["compiled"]
        else "made the aspect grid"
        if report["steps"]["aspect"] != "cached"
        else "up to date"
    )
    text = f"qspm warm: {word} in {report['seconds']} s ({steps})"
    emit(args, report, text)
    return EXIT_OK


def register(sub) -> None:
    wp = sub.add_parser(
        "warm",
        help="build the aspect grid and fields and compile every kernel the services use, once "
        "(./run does this; re-run only when a kernel source changed)",
    )
    wp.add_argument("--force", action="store_true", help="compile and load every step even if the stamp says warm")
    add_json(wp)
    wp.set_defaults(func=cmd_warm)
