"""SIGINT and SIGTERM stop a process's main loop, without the deadlock of Event.set in a handler.

A Python signal handler runs in the main thread between two bytecodes, possibly while that
thread holds the lock of the very Event it waits on (inside `stop.wait(timeout)`, just
after waking). A handler that calls `stop.set()` then waits for that lock forever: seen as
a `qspm up` that ignored SIGTERM, leaving its real-time services running, with one blocked
handler per signal sent. So the handler only writes a byte to a pipe, and a watcher thread
sets the event.
"""

from __future__ import annotations

import os
import signal
import threading


def stop_on_signals(stop: threading.Event, signals: tuple[int, ...] = (signal.SIGINT, signal.SIGTERM)) -> None:
    """Have `signals` set `stop` (call from the main thread, as signal.signal requires)."""
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)

    def on_signal(signum: int, _frame) -> None:
        try:
            os.write(write_fd, bytes([signum]))
        except BlockingIOError:  # the pipe is full: a stop is already on its way
            pass

    def watch() -> None:
        os.read(read_fd, 1)
        stop.set()

    threading.Thread(target=watch, name="stop-on-signal", daemon=True).start()
    for sig in signals:
        signal.signal(sig, on_signal)
