"""`qspm bench viz`: what the viz service costs, and what it does to the motion's figures.

One run, two stacks one after the other on the same host: one without the viz service, one
with it (`qspm up --viz`) and a Foxglove client subscribed to everything. Measured:
- the viz process's CPU (its own user + system time over a window, as a share of one core)
  at rest (no client), with a client that reads everything, and with that client plus one
  that subscribes to everything and never reads (a slow client: the server drops its oldest
  messages, so the viz service's memory must not grow);
- what the reading client gets per second (joint states, frame transforms);
- side by side on both stacks: the e-stop latency (put -> quick stop on every drive) and the
  flood (`qspm fuzz --flood`: a burst of reset requests while a reset runs, an e-stop in it).
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

from planner.paper import TABLE1_DEG
from qspm.bench.foxglove_client import Foxglove
from qspm.bench.latency import estop_latency
from qspm.fuzz.memory import rss_kib
from qspm.harness import Running
from services.reset_machine import ESTOP_HOLDOFF_S

WINDOW_S = 10.0  # each CPU window


def cpu_seconds(pid: int) -> float:
    """A process's user + system CPU time so far (s), all its threads."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def cpu_share(pid: int, seconds: float) -> float:
    """The share of one core the process used over the next `seconds`."""
    c0, t0 = cpu_seconds(pid), time.monotonic()
    time.sleep(seconds)
    return round((cpu_seconds(pid) - c0) / (time.monotonic() - t0), 4)


class Reader(threading.Thread):
    """A Foxglove client that subscribes to everything and reads it all, counting per topic."""

    def __init__(self, url: str) -> None:
        super().__init__(daemon=True)
        self.fox = Foxglove(url)
        self.fox.pump(1.5)
        self.fox.subscribe_all()
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            self.fox.pump(0.2)
            self.fox.subscribe_all()  # channels advertised since (keys first published later)

    def rates(self, seconds: float) -> dict[str, float]:
        """Messages a second per topic over the next `seconds`."""
        before = {t: len(v) for t, v in self.fox.got.items()}
        time.sleep(seconds)
        return {t: round((len(v) - before.get(t, 0)) / seconds, 1) for t, v in list(self.fox.got.items())}

    def close(self) -> None:
        self.stop.set()
        self.join(timeout=5)
        self.fox.close()


def _motion_figures(running: Running, session, estop_trials: int, flood_n: int) -> dict:
    from qspm.fuzz.flood import flood
    from services import client

    out = {"estop": estop_latency(running, session, running.keys, trials=estop_trials, stale_trials=0)}
    time.sleep(ESTOP_HOLDOFF_S + 0.5)  # the last trial's e-stop must not refuse the reset the flood meets
    probe = client.open_session(running.cfg)
    try:
        f = flood(running.cfg, probe, running.keys, Path(running.info["logs"]), n=flood_n, pids=running.info["pids"])
    finally:
        probe.close()
    out["flood"] = {
        k: f.get(k)
        for k in (
            "estop_to_quick_stop_ms",
            "motor_state_delay_ms",
            "motor_state_gap_ms",
            "command_delivery_ms",
            "main_reset",
            "main_move_seen_before_burst",
            "unaccounted",
        )
    }
    return out


def viz_costs(
    port: int = 17476, estop_trials: int = 30, flood_n: int = 2000, window_s: float = WINDOW_S, progress=None
):
    """The report (see the module's docstring)."""
    say = progress or (lambda _line: None)
    report: dict = {"window_s": window_s}
    say("viz: the stack without the viz service")
    with (running := Running(port, start_deg=list(TABLE1_DEG[0]))) as session:
        report["without_viz"] = _motion_figures(running, session, estop_trials, flood_n)
    say("viz: the stack with the viz service")
    with (running := Running(port + 1, start_deg=list(TABLE1_DEG[0]), up_args=["--viz", "0"])) as session:
        pid, url = running.info["pids"]["viz"], running.info["viz"]
        time.sleep(2.0)
        cpu = {"at_rest": cpu_share(pid, window_s)}
        say(f"viz: at rest {cpu['at_rest']:.1%} of a core; a client reading everything")
        reader = Reader(url)
        reader.start()
        try:
            time.sleep(1.0)
            c0, t0 = cpu_seconds(pid), time.monotonic()
            rates = reader.rates(window_s)
            cpu["one_client"] = round((cpu_seconds(pid) - c0) / (time.monotonic() - t0), 4)
            say(f"viz: one client {cpu['one_client']:.1%}; and a client that never reads")
            slow = Foxglove(url)
            slow.pump(1.0)
            slow.subscribe_all()  # and never reads again
            rss0 = rss_kib(pid)
            c0, t0 = cpu_seconds(pid), time.monotonic()
            rates_with_slow = reader.rates(window_s)
            cpu["with_a_slow_client"] = round((cpu_seconds(pid) - c0) / (time.monotonic() - t0), 4)
            rss1 = rss_kib(pid)
            say("viz: the e-stop and the flood with the viz service and its client")
            report["with_viz"] = _motion_figures(running, session, estop_trials, flood_n)
            slow.close()
        finally:
            reader.close()
    keys = running.keys
    picked = (keys.encoders_js, keys.arm_cp, "/scene/frames", "/joint_space/scene", "/scene/mechanism")
    report |= {
        "viz_cpu_share_of_a_core": cpu,
        "client_rates_per_s": {t: rates.get(t) for t in picked},
        "client_rates_with_a_slow_client_per_s": {t: rates_with_slow.get(t) for t in picked},
        "viz_rss_kib_with_a_slow_client": {"before": rss0, "after": rss1},
        "ok": True,
    }
    return report
