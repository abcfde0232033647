"""Compiling and certifying a move off the motor service's real-time threads.

`motion.compile.compile_move` runs the certifier and the curve prediction: milliseconds to
tens of milliseconds of computation with no fixed bound (the path's length, the strategy
ladder's fallbacks). On the control thread it would hold the control cycle, the stop thread's
tube checks and, through the GIL, the encoder and e-stop callbacks for that long. Here it runs
on one worker thread at the lowest real-time priority: the compiled kernels release the GIL
and every thread on the motion's path has a higher priority, so they preempt it whenever they
have work (its Python parts give the GIL up within the process's switch interval). One move at a time (the controller
takes no second move_jp while one compiles); its outcome goes back to the control thread as
a `MoveCompiled` event.
"""

from __future__ import annotations

import contextlib
import os
import queue
import threading
import time

from motion.compile import Certify, Drives, MoveRefused, compile_move
from services.motor_events import CompileMove, MoveCompiled

COMPILER_FIFO = 1  # below every real-time thread of the stack (drivers/realtime.py PRIORITY)
COMPILER_NICE = -10  # where the process is not real-time


def compile_job(job: CompileMove, drives: Drives, certify: Certify) -> MoveCompiled:
    """A taken move compiled and certified from the state it was taken at, and how long that
    took; a bug in the compile refuses the move (INTERNAL), never leaves it compiling."""
    m = job.msg
    t0 = time.perf_counter()
    try:
        outcome = compile_move(m.move_id, m.waypoints, m.strategy, m.tolerance, job.q, drives, certify)
    except Exception as exc:
        outcome = MoveRefused("INTERNAL", f"compiling the move failed: {type(exc).__name__}: {exc}"[:300])
    return MoveCompiled(m.move_id, outcome, job.q, time.perf_counter() - t0)


class MoveCompiler:
    """One worker thread: `submit` a job, `take` its outcome (from the control thread)."""

    def __init__(self, drives: Drives, certify: Certify, log) -> None:
        self.drives, self.certify, self.log = drives, certify, log
        self.jobs: queue.Queue[CompileMove | None] = queue.Queue(maxsize=1)
        self.done: queue.Queue[MoveCompiled] = queue.Queue(maxsize=1)
        self.thread = threading.Thread(target=self._run, daemon=True, name="move-compiler")
        self.thread.start()

    def submit(self, job: CompileMove) -> None:
        """Start compiling `job` (the controller allows one at a time, so the slot is free)."""
        self.jobs.put_nowait(job)

    def take(self) -> MoveCompiled | None:
        """The finished compile, if there is one (never blocks)."""
        try:
            return self.done.get_nowait()
        except queue.Empty:
            return None

    def close(self) -> None:
        with contextlib.suppress(queue.Full):  # (a job still waiting: the worker takes it first)
            self.jobs.put(None, timeout=5.0)
        self.thread.join(5.0)

    def _run(self) -> None:
        self._lowest_priority()
        while (job := self.jobs.get()) is not None:
            self.done.put(compile_job(job, self.drives, self.certify))

    def _lowest_priority(self) -> None:
        """This thread only (Linux schedules threads). In a real-time process: SCHED_FIFO at
        COMPILER_FIFO, the lowest real-time priority, behind every thread on the motion's path
        (drivers/realtime.py PRIORITY: all of them preempt it at once) and ahead of ordinary
        work beside the stack, so a move does not wait on a busy host to start. Otherwise the
        process's own policy at COMPILER_NICE."""
        try:
            if os.sched_getscheduler(0) == os.SCHED_FIFO:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(COMPILER_FIFO))
                self.log("move_compiler", policy="fifo", priority=COMPILER_FIFO)
                return
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), COMPILER_NICE)
            self.log("move_compiler", policy="other", nice=COMPILER_NICE)
        except (OSError, AttributeError) as exc:  # no CAP_SYS_NICE, or not Linux: as the process
            self.log("move_compiler", policy="inherited", why=getattr(exc, "strerror", None) or str(exc))
