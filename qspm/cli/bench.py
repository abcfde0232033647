"""`qspm bench ex1|ex2|ex3|latency|safety|throughput|startup`: the paper's experiments, the stack's
latency, the safety campaign, plan throughput and start-up."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from qspm.cli import bench_stack
from qspm.cli.bench_stack import SAFETY_RESETS, SOAK_S, parse_strategies
from qspm.cli.common import EXIT_FAILED, EXIT_OK, BenchProgress, CliError, Context, add_json, emit

_ROOT = Path(__file__).resolve().parents[2]
BOUNDARY_POINTS = 50
LATENCY_QUERIES = 200


def cmd_bench(ctx: Context, args: argparse.Namespace) -> int:
    from qspm.cli.common import need_bench_extra

    need_bench_extra("qspm bench")
    from pathlib import Path

    from qspm.bench import paper as bench

    if args.experiment == "throughput":
        return _throughput(args)
    if args.experiment == "startup":
        return _startup(ctx, args)
    if args.experiment == "report":
        from qspm.cli.report import cmd_report

        return cmd_report(ctx, args)
    if args.experiment == "aspect":
        return _aspect(ctx, args, bench)
    if args.experiment == "safety":
        return bench_stack.run_safety(args, bench)
    if args.experiment == "interference":
        return bench_stack.run_interference(args, bench)
    if args.experiment == "jerk":
        return _jerk(ctx, args, bench)
    if args.experiment == "tube":
        return _tube(ctx, args, bench)
    if args.experiment == "viz":
        return bench_stack.run_viz(args, bench)
    if args.experiment == "soak":
        return bench_stack.run_soak(args, bench)
    if args.experiment in ("ex3", "latency"):
        return _live(args, bench)
    args.n = args.n or BOUNDARY_POINTS
    if args.n < 2:
        raise CliError("INVALID_REQUEST", "--n must be at least 2")
    from planner.api import Planner

    planner = Planner(ctx.checker, ctx.aspect())
    with BenchProgress(ctx.quiet) as prog:
        report = bench.run(
            planner,
            args.experiment,
            args.n,
            seed=args.seed,
            timeout=args.timeout,
            progress=prog.update,
            with_reference=not args.no_reference,
            metric=args.metric,
        )
    report["machine"] = bench.machine_info()
    files = bench.write_outputs(report, Path(args.out)) if args.out else []
    public = {k: v for k, v in report.items() if not k.startswith("_")}
    public["files"] = [str(f) for f in files]
    public["ok"] = True
    emit(args, public, _bench_table(public))
    return EXIT_OK


def _live(args: argparse.Namespace, bench) -> int:
    """ex3 and latency: on a stack they start."""
    from pathlib import Path

    if args.experiment == "ex3":
        from qspm.bench.ex3 import ex3

        strategies = parse_strategies(args.strategy or "paper,synchronized,smooth")
        if args.ptp < 0:
            raise CliError("INVALID_REQUEST", "--ptp must be 0 or more")
        if not 1 <= args.trials <= 4:
            raise CliError("INVALID_REQUEST", "--trials takes 1 to 4 (Table 1's points, in order)")
        out = ex3(
            port=args.port,
            out=Path(args.out) if args.out else None,
            strategies=strategies,
            ptp=args.ptp,
            seed=args.seed,
            trials=args.trials,
        )
        rows = [
            f"trial {r['trial']} {r['strategy']:12s} settling {r.get('settling_s')} s, residual {r.get('residual_deg')} deg, "
            f"motion / bound {r.get('ratio_to_bound')}, peak jerk {r.get('peak_jerk_deg_s3')} deg/s^3"
            for r in out["rows"]
            if r["kind"] == "trial"
        ]
        text = "\n".join(
            rows + [f"summary {out['summary']}", f"motion {out['motion']}", f"paper avg {out['paper_avg']}"]
        )
    else:
        from qspm.bench.latency import latency

        out = latency(port=args.port, n=args.n or LATENCY_QUERIES)
        text = json.dumps(out)
    out["machine"] = bench.machine_info()
    emit(args, out, text)
    return EXIT_OK if out.get("ok") else EXIT_FAILED


def morphology_rows(rep: dict) -> list[tuple]:
    """(morphology, n, p50, p99, mean wall ms, the paper's Table 2 mean or "") for every
    morphology of an Ex1/Ex2 report that has queries: the table both the CLI and the
    Benchmarks page print."""
    paper = rep["paper_table2_ms"]
    return [
        (name, t["n"], t["p50"], t["p99"], t["mean"], paper.get(name, ("",))[0])
        for name, row in rep["ours"]["by_morphology"].items()
        if (t := row["wall_ms"])["n"]
    ]


def _bench_table(rep: dict) -> str:
    """Human summary: one row per morphology, ours next to the paper's Table 2 and RRT-Connect."""
    ours = rep["ours"]
    lines = [
        f"{rep['experiment']}: {ours['queries']} queries, success {ours['success_rate']:.1%}, share {ours['share']}"
    ]
    lines.append(f"{'morphology':<14}{'n':>6}{'p50 ms':>10}{'p99 ms':>10}{'mean ms':>10}{'paper mean':>12}")
    for name, n, p50, p99, mean, ref in morphology_rows(rep):
        lines.append(f"{name:<14}{n:>6}{p50:>10.3f}{p99:>10.3f}{mean:>10.3f}{ref!s:>12}")
    rr = rep["rrtconnect"]["by_morphology"]["general"]["wall_ms"]
    lines.append(f"RRT-Connect alone: p50 {rr.get('p50')} ms, p99 {rr.get('p99')} ms")
    speed, length = rep["rrt_over_ours_time_ratio"].get("p50"), rep["ours_over_rrt_length_ratio"].get("p50")
    lines.append(f"RRT time / ours: p50 {speed}; ours length / RRT: p50 {length}")
    if "time" in rep:
        r = rep["time"]["motion_over_bound"]
        lines.append(f"motion time / grid bound: p50 {r.get('p50')}, p99 {r.get('p99')}, max {r.get('max')}")
    if "reference" in rep:
        r = rep["reference"]["ours_over_reference_length"]
        lines.append(f"ours length / reference: p50 {r.get('p50')}, p95 {r.get('p95')}")
    return "\n".join(lines)


def _aspect(ctx: Context, args: argparse.Namespace, bench) -> int:
    resolutions = tuple(args.resolution or (1.0, 0.5))
    if not all(0.25 <= r <= 10 for r in resolutions) or not (1 <= (args.n or 3) <= 50):
        raise CliError("INVALID_REQUEST", "--resolution must be in [0.25, 10] degrees and --n in [1, 50]")
    with BenchProgress(ctx.quiet) as prog:
        out = bench.aspect_build(ctx.checker, resolutions, repeat=args.n or 3, progress=prog.update)
    out["machine"] = bench.machine_info()
    out["ok"] = True
    rows = [
        f"{r['resolution_deg']} deg: build p50 {r['build_s'].get('p50')} s, p99 {r['build_s'].get('p99')} s "
        f"(first {r['first_build_s']} s), {r['cells_in_aspect']} cells, {r['certified_share']:.0%} certified, "
        f"{r['memory_mb']} MB in memory, {r['disk_mb']} MB on disk"
        for r in out["rows"]
    ]
    emit(args, out, "\n".join(rows))
    return EXIT_OK


def _startup(ctx: Context, args: argparse.Namespace) -> int:
    from qspm.bench.paper import machine_info
    from qspm.bench.startup import startup

    replicas = tuple(int(r) for r in (args.replicas or (1, 3)))
    repeat = args.n or 3
    if not all(1 <= r <= 8 for r in replicas) or not 1 <= repeat <= 20:
        raise CliError("INVALID_REQUEST", "--replicas must be in [1, 8] and --n (runs of each) in [1, 20]")
    with BenchProgress(ctx.quiet) as prog:
        out = startup(port=args.port, repeat=repeat, replicas=replicas, cold=not args.no_cold, progress=prog.update)
    out["machine"] = machine_info()
    lines = []
    for key, row in out["rows"].items():
        med = row["median"]
        if not med:
            lines.append(f"{key}: failed {row['errors']}")
            continue
        procs = ", ".join(
            f"{n} {p['start_to_ready_s']} s"
            + (f" (alone {p['alone_start_to_ready_s']} s)" if p.get("alone_start_to_ready_s") else "")
            + f" / {p['uss_mb']} MB uss"
            for n, p in med["processes"].items()
        )
        lines.append(f"{key} (median of {row['runs']}): stack {med['stack_ready_s']} s; {procs}")
    emit(args, out, "\n".join(lines))
    return EXIT_OK if out["ok"] else EXIT_FAILED


def _throughput(args: argparse.Namespace) -> int:
    from qspm.bench.throughput import throughput
    from qspm.cli.stack import client_config, open_client
    from services.keys import Keys

    args.seconds = 20.0 if args.seconds is None else args.seconds
    if not (1 <= args.clients <= 256) or not (0 < args.seconds <= 3600):
        raise CliError("INVALID_REQUEST", "--clients must be in [1, 256] and --seconds in (0, 3600]")
    cfg = client_config(args)
    session = open_client(cfg, wait_s=2.0)
    try:
        out = throughput(session, Keys(cfg.dev), clients=args.clients, seconds=args.seconds, seed=args.seed)
    finally:
        session.close()
    from qspm.bench.paper import machine_info

    out["machine"] = machine_info()
    text = (
        f"{out['queries_per_s']} plans/s with {out['clients']} clients over {out['replicas']} replicas; "
        f"latency {out['latency_ms']}; per replica {out['per_replica']}; errors {out['errors']}"
    )
    emit(args, out, text)
    return EXIT_OK if out.get("ok") else EXIT_FAILED


def _tube(ctx: Context, args: argparse.Namespace, bench) -> int:
    """What planning in the execution tube costs (bench.tube_cost), Ex1 and Ex2 side by side."""
    from motion.budget import planning_tube
    from planner.api import Planner
    from services.config import load_config, load_device_and_geometry

    n = args.n or BOUNDARY_POINTS
    if n < 2:
        raise CliError("INVALID_REQUEST", "--n must be at least 2")
    tube = planning_tube(load_device_and_geometry(load_config()).device)
    line, in_tube = Planner(ctx.checker, ctx.aspect()), Planner(ctx.checker, ctx.aspect(), tube=tube)
    metric = args.metric
    with BenchProgress(ctx.quiet) as prog:
        out = bench.tube_cost(
            line, in_tube, n, seed=args.seed, timeout=args.timeout, metric=metric, progress=prog.update
        )
    out["machine"] = bench.machine_info()
    text = "\n".join(
        f"{k}: in tube {v['in_tube_share']:.1%} of {v['answered']}; L-inf x{v['linf_ratio'].get('p50')} (p99 "
        f"{v['linf_ratio'].get('p99')}); wall ms p50 {v['wall_ms_path_only'].get('p50')} -> {v['wall_ms_tube'].get('p50')}"
        for k, v in out.items()
        if k in ("ex1", "ex2")
    )
    emit(args, out, text)
    return EXIT_OK


def _jerk(ctx: Context, args: argparse.Namespace, bench) -> int:
    """`qspm bench jerk`: the jerk limit's price on the Table 1 resets, predicted (no stack)."""
    from drivers.sc040b import table_a3_limits
    from motion.budget import planning_tube
    from motion.model import Motion
    from planner.api import Planner
    from planner.paper import TABLE1_DEG
    from qspm.bench.motion import jerk_tradeoff
    from services.config import load_config, load_device_and_geometry

    device = load_device_and_geometry(load_config()).device
    planner = Planner(ctx.checker, ctx.aspect(), tube=planning_tube(device))
    out = jerk_tradeoff(
        planner, Motion.of(device), table_a3_limits(device.motors), device.motors.gear_ratio, TABLE1_DEG
    )
    out["machine"] = bench.machine_info()
    text = "\n".join(
        f"start {r['start']} {r.get('strategy')} jerk {r.get('jerk_max_deg_s3')}: x{r.get('ratio_to_bound')} of the "
        f"bound, peak jerk {r.get('peak_jerk_deg_s3')} deg/s^3 ({r.get('peak_jerk_over_synchronized')} of synchronized)"
        for r in out["rows"]
    )
    emit(args, out, text)
    return EXIT_OK


def register(sub) -> None:
    bn = sub.add_parser(
        "bench",
        help="benchmarks: ex1, ex2 (planner); tube (what planning in the execution tube costs); "
        "aspect (its build); ex3, latency, safety (a stack they start; safety judges every measured "
        "state of random resets); soak (a long mixed load: the feed's timing, every reset answered); "
        "throughput (a running stack); startup (qspm up, warm and cold); "
        "report (run them and rewrite docs/benchmarks.md and the README's figures)",
    )
    bn.add_argument(
        "experiment",
        choices=(
            "ex1",
            "ex2",
            "tube",
            "aspect",
            "ex3",
            "interference",
            "jerk",
            "latency",
            "safety",
            "throughput",
            "startup",
            "viz",
            "soak",
            "report",
        ),
    )
    bn.add_argument("--port", type=int, default=17470, help="ex3/latency: router port of the stack they start")
    bn.add_argument(
        "--strategy",
        metavar="A,B",
        help="ex3: the execution strategies to compare, side by side (default paper,synchronized,smooth); "
        "interference: the one its moves run (default smooth)",
    )
    bn.add_argument(
        "--ptp", type=int, default=0, metavar="N", help="ex3: also N random point-to-point moves per strategy"
    )
    bn.add_argument(
        "--trials", type=int, default=4, metavar="N", help="ex3: the first N of the four Table 3 trials (default all)"
    )
    bn.add_argument(
        "--resets", type=int, default=100, metavar="N", help="interference: push-free resets counted for false aborts"
    )
    bn.add_argument(
        "--n",
        type=int,
        help=f"ex1/ex2: boundary points (ex2: n*(n-1) pairs; default {BOUNDARY_POINTS}); "
        f"latency: plan queries (default {LATENCY_QUERIES}); safety: resets (default {SAFETY_RESETS})",
    )
    _more_flags(bn)
    from services.config import add_zenoh_flags

    add_zenoh_flags(bn)
    add_json(bn)
    bn.set_defaults(func=cmd_bench)


def _more_flags(bn) -> None:
    """The sizes, outputs and report flags of `qspm bench`."""
    bn.add_argument("--seed", type=int, default=0)
    bn.add_argument(
        "--resolution",
        type=float,
        action="append",
        metavar="DEG",
        help="aspect: grid resolution to build at (repeatable; default 1 and 0.5); --n builds each",
    )
    bn.add_argument("--timeout", type=float, default=1.0, help="per-query timeout, seconds")
    bn.add_argument("--out", metavar="DIR", help="write bench-<exp>.json and a Fig. 9-like PNG here")
    bn.add_argument("--no-reference", action="store_true", help="skip the near-optimal reference paths")
    bn.add_argument(
        "--metric",
        choices=("length", "time"),
        default="length",
        help="ex1/ex2: what our planner minimises; time also reports motion time against the grid bound",
    )
    bn.add_argument(
        "--replicas",
        type=int,
        action="append",
        metavar="N",
        help="startup: planner replicas of a run (repeatable; default 1 and 3); --n runs of each",
    )
    bn.add_argument("--no-cold", action="store_true", help="startup: warm runs only (no run from empty caches)")
    bn.add_argument(
        "--only", metavar="A,B", help="report: these benchmarks only (ex1, ex2, time, latency, ex3, startup, fresh)"
    )
    bn.add_argument(
        "--quick", action="store_true", help="report: small sizes (a check that it works, not figures to keep)"
    )
    bn.add_argument("--page", default=str(_ROOT / "docs" / "benchmarks.md"), help="report: the page to rewrite")
    bn.add_argument(
        "--readme",
        default=str(_ROOT / "README.md"),
        help="report: the README whose figures table to rewrite ('' for none)",
    )
    bn.add_argument("--clients", type=int, default=8, help="throughput: concurrent closed-loop clients")
    bn.add_argument(
        "--flood-every",
        type=float,
        default=60.0,
        metavar="S",
        help="soak: a flood of hostile puts this often (0: none)",
    )
    bn.add_argument("--flood-n", type=int, default=2000, metavar="N", help="soak: hostile puts per flood")
    bn.add_argument("--busy", type=int, default=2, metavar="N", help="soak: busy loops beside the stack")
    bn.add_argument(
        "--containers",
        action="store_true",
        help="soak: the stack as containers (docker/compose.yaml; the image built first if need be)",
    )
    bn.add_argument(
        "--seconds",
        type=float,
        help="throughput: how long to load the stack (default 20); viz: each CPU window (default 10); "
        f"soak: how long it runs (default {SOAK_S:g})",
    )
