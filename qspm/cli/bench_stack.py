"""The `qspm bench` experiments that start a stack of their own and load it: safety, soak,
interference, viz (qspm/cli/bench.py dispatches to them)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from qspm.cli.common import EXIT_FAILED, EXIT_OK, CliError, emit

SAFETY_RESETS = 500
SOAK_S = 1800.0


def parse_strategies(text: str) -> tuple[str, ...]:
    """`--strategy a,b`: known, distinct names in their order."""
    from motion.model import STRATEGIES

    names = tuple(dict.fromkeys(x.strip() for x in text.split(",") if x.strip()))
    unknown = [x for x in names if x not in STRATEGIES]
    if not names or unknown:
        raise CliError("INVALID_REQUEST", f"--strategy takes names from {', '.join(STRATEGIES)}; got {text!r}")
    return names


def run_safety(args: argparse.Namespace, bench) -> int:
    """The safety campaign (qspm/bench/safety.py): ok when no measured state was invalid or outside A3."""
    from qspm.bench import safety

    n = args.n or SAFETY_RESETS
    if n < 1:
        raise CliError("INVALID_REQUEST", "--n must be at least 1")
    out = safety.campaign(n, seed=args.seed, port=args.port, progress=safety.print_progress)
    out["machine"] = bench.machine_info()
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "bench-safety.json").write_text(json.dumps(out, indent=2))
    j = out["judged"]
    text = (
        f"{out['resets']} resets in {out['seconds']} s, {out['estops']} e-stopped; outcomes {out['outcomes']}\n"
        f"{j['states']} distinct measured states of {out['samples']}: {j['invalid']} invalid, "
        f"{j['outside_a3']} outside A3, smallest clearance {j['min_clearance_mm']} mm\n"
        f"moves in the tube {out['moves_in_tube']}, in it beyond a start zone "
        f"{out['moves_in_tube_beyond_a_start_zone']}, along the curve only {out['moves_curve_only']}; "
        f"tube deviation (deg) {out['tube_deviation_deg']}"
    )
    emit(args, {k: v for k, v in out.items() if k != "rows" or args.out is None}, text)
    return EXIT_OK if out["ok"] else EXIT_FAILED


def run_soak(args: argparse.Namespace, bench) -> int:
    """The soak (qspm/bench/soak.py): ok when its targets are met."""
    from qspm.bench import soak

    seconds = args.seconds if args.seconds is not None else SOAK_S
    if seconds <= 0 or args.flood_every < 0 or args.flood_n < 1 or args.busy < 0:
        raise CliError("INVALID_REQUEST", "soak: --seconds > 0, --flood-every >= 0, --flood-n >= 1, --busy >= 0")
    out = soak.soak(
        seconds,
        port=args.port,
        seed=args.seed,
        flood_every_s=args.flood_every,
        flood_n=args.flood_n,
        busy_loops=args.busy,
        progress=None if args.json else soak.print_progress,
        keep_logs=Path(args.out) if args.out else None,
        containers=args.containers,
    )
    out["machine"] = bench.machine_info()
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "bench-soak.json").write_text(json.dumps(out, indent=2))
    f = out["feed"] or {}
    text = (
        f"{out['stack']}: {out['resets']} resets in {out['seconds']} s "
        f"({out['floods']} floods of {out['flood_puts']} hostile puts, "
        f"{out['estops']} e-stopped): {out['outcomes']}; unanswered {out['unanswered']}; after floods {out['after_flood']}\n"
        f"feed inter-arrival at the motor service over {f.get('n')} readings: p50 {f.get('p50_ms')} ms, "
        f"p99 {f.get('p99_ms')} ms, p99.99 {f.get('p99_99_ms')} ms, max {f.get('max_ms')} ms; "
        f"watchdog stops {out['watchdog_stops']}\ntargets {out['targets']}"
    )
    emit(args, out, text)
    return EXIT_OK if out["ok"] else EXIT_FAILED


def run_interference(args: argparse.Namespace, bench) -> int:
    """`qspm bench interference`: pushes on the simulated handle mid-move, then push-free resets."""
    from qspm.bench.interference import interference, main_progress

    pushes = 50 if args.n is None else args.n
    if pushes < 0 or args.resets < 0:
        raise CliError("INVALID_REQUEST", "--n and --resets must be 0 or more")
    (strategy,) = parse_strategies(args.strategy or "smooth")[:1]
    out = interference(
        port=args.port + 2, pushes=pushes, resets=args.resets, strategy=strategy, seed=args.seed, progress=main_progress
    )
    out["machine"] = bench.machine_info()
    s = out["summary"]
    text = "\n".join(
        f"{k}: {v['detected']}/{v['pushes']} pushes handed back, latency {v['latency_ms']} ms, "
        f"excursion max {v['excursion_deg_max']} deg, {v['false_aborts']}/{v['push_free_resets']} false aborts"
        for k, v in s.items()
    )
    emit(args, out, text)
    return EXIT_OK if out.get("ok") else EXIT_FAILED


def run_viz(args: argparse.Namespace, bench) -> int:
    """`qspm bench viz`: the viz service's CPU at rest and with clients, the e-stop and the flood beside it."""
    from qspm.bench.interference import main_progress
    from qspm.bench.viz import WINDOW_S, viz_costs

    trials = 30 if args.n is None else args.n
    seconds = WINDOW_S if args.seconds is None else args.seconds
    if trials < 1 or not 1.0 <= seconds <= 600:
        raise CliError("INVALID_REQUEST", "--n (e-stop trials) must be 1 or more and --seconds in [1, 600]")
    out = viz_costs(port=args.port + 6, estop_trials=trials, window_s=seconds, progress=main_progress)
    out["machine"] = bench.machine_info()
    cpu = out["viz_cpu_share_of_a_core"]
    e0, e1 = out["without_viz"]["estop"]["estop_to_quick_stop_ms"], out["with_viz"]["estop"]["estop_to_quick_stop_ms"]
    text = (
        f"viz CPU (share of a core): at rest {cpu['at_rest']}, one client {cpu['one_client']}, "
        f"with a slow client {cpu['with_a_slow_client']}; e-stop p50/p99 without viz {e0.get('p50')}/{e0.get('p99')} ms, "
        f"with viz and a client {e1.get('p50')}/{e1.get('p99')} ms; client rates {out['client_rates_per_s']}"
    )
    emit(args, out, text)
    return EXIT_OK
