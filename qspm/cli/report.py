"""`qspm bench report`: run the benchmarks and rewrite their tables in the docs' Benchmarks page
and the README's current-figures table, each between its markers, with the machine they ran on.

A section of the page is `<!-- bench:NAME -->` ... `<!-- /bench:NAME -->`; the README's is
`<!-- figures -->` ... `<!-- /figures -->`. Only the benchmarks run this time are rewritten
(`--only`), so a quick run of one of them never erases the others' figures.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from qspm.cli.common import EXIT_FAILED, EXIT_OK, CliError, Context, emit

ROOT = Path(__file__).resolve().parents[2]
# name -> (full size, quick size): what each benchmark runs at
SIZES = {
    "ex1": (200, 20),
    "ex2": (25, 5),
    "time": (100, 10),
    "latency": (200, 20),
    "startup": (3, 1),
    "ex3": (1, 1),
    "fresh": (1, 1),
}
ALL = tuple(SIZES)


def _md_table(header: list[str], rows: list[list[object]]) -> str:
    line = lambda cells: "| " + " | ".join("" if c is None else str(c) for c in cells) + " |"  # noqa: E731
    return "\n".join([line(header), line(["---"] * len(header)), *(line(r) for r in rows)])


def _planner_bench(ctx: Context, experiment: str, n: int, metric: str, headline: bool = False) -> tuple[dict, str]:
    """Ex1 or Ex2 as a table; with `headline`, its time ratio is the README's Ex1 figure."""
    from planner.api import Planner
    from qspm.bench import paper as bench
    from qspm.cli.bench import morphology_rows

    rep = bench.run(Planner(ctx.checker, ctx.aspect()), experiment, n, with_reference=False, metric=metric)
    rows = [list(r) for r in morphology_rows(rep)]
    rr = rep["rrtconnect"]["by_morphology"]["general"]["wall_ms"]
    rows.append(["RRT-Connect alone", rr.get("n"), rr.get("p50"), rr.get("p99"), rr.get("mean"), ""])
    table = _md_table(["queries", "n", "p50 ms", "p99 ms", "mean ms", "paper mean ms"], rows)
    ratio = rep["rrt_over_ours_time_ratio"].get("p50")
    extra = (
        f"\n\nRRT-Connect time / ours, per query: p50 {ratio}×; ours length / RRT-Connect's: p50 "
        f"{rep['ours_over_rrt_length_ratio'].get('p50')}; success {rep['ours']['success_rate']:.1%}."
    )
    if "time" in rep:
        r = rep["time"]["motion_over_bound"]
        extra += f" Motion time / the grid's L∞ bound: p50 {r.get('p50')}, p99 {r.get('p99')}, max {r.get('max')}."
    return ({"rrt_over_ours_p50": ratio} if headline else {}), table + extra


def _latency(port: int, n: int) -> tuple[dict, str]:
    from qspm.bench.latency import latency

    out = latency(port=port, n=n, estop_trials=max(5, n // 4))
    keys = [
        ("plan round trip", "plan_rtt_ms"),
        ("bare queryable, same router", "fabric_rtt_ms"),
        ("e-stop put → quick stop on every drive", "estop_to_quick_stop_ms"),
        ("stale encoder → quick stop", "stale_encoder_to_quick_stop_ms"),
    ]
    rows = [
        [
            label,
            out.get(k, {}).get("n"),
            out.get(k, {}).get("p50"),
            out.get(k, {}).get("p99"),
            out.get(k, {}).get("max"),
        ]
        for label, k in keys
    ]
    table = _md_table(["what", "n", "p50 ms", "p99 ms", "max ms"], rows)
    return {
        "plan_rtt_p50_ms": out.get("plan_rtt_ms", {}).get("p50"),
        "estop_p99_ms": out.get("estop_to_quick_stop_ms", {}).get("p99"),
    }, table


def _ex3(port: int) -> tuple[dict, str]:
    from qspm.bench.ex3 import ex3

    work = Path(tempfile.mkdtemp(prefix="qspm-ex3-"))
    out = ex3(port=port, strategies=("paper", "synchronized", "smooth"), out=work)
    shutil.copy(work / "bench-ex3-motion.png", ROOT / "docs" / "img" / "bench-ex3-motion.png")  # the page shows it
    return {"ex3_ok": out.get("ok")}, ex3_table(out)


def ex3_table(out: dict) -> str:
    """The Table 1 rows of a `qspm bench ex3` report as the Benchmarks page shows them."""
    rows = [
        [
            r["trial"],
            r["strategy"],
            r.get("motion_s"),
            r.get("bound_s"),
            r.get("ratio_to_bound"),
            r.get("settling_s"),
            r.get("residual_deg"),
            r.get("final_error_deg"),
            r.get("tube_deviation_deg"),
            r.get("peak_jerk_deg_s3"),
            r.get("peak_accel_deg_s2"),
        ]
        for r in out["rows"]
        if r["kind"] == "trial"
    ]
    table = _md_table(
        [
            "trial",
            "strategy",
            "motion s",
            "L∞ bound s",
            "motion / bound",
            "5 % settling s (per joint)",
            "residual deg",
            "final error deg",
            "tube deviation deg",
            "peak jerk °/s³",
            "peak accel °/s²",
        ],
        rows,
    )
    f = out["filter"]
    return table + (
        f"\n\nJerk and acceleration from the 200 Hz encoder feed: {f['what']}, {f['window_s']} s window, order "
        f"{f['order']}; the filter reads {f['floor_peak_jerk_deg_s3']} °/s³ off a quantised constant-speed motion."
        f"\n\nThe paper's Table 3 averages: {out['paper_avg']}."
    )


def _startup(port: int, repeat: int, quick: bool) -> tuple[dict, str]:
    from qspm.bench.startup import startup

    out = startup(port=port, repeat=repeat, replicas=(1,) if quick else (1, 3), cold=not quick)
    rows = []
    for key, row in out["rows"].items():
        med = row["median"]
        for name, p in (med or {}).get("processes", {}).items():
            rows.append(
                [
                    key,
                    name,
                    p["start_to_ready_s"],
                    p.get("alone_start_to_ready_s", ""),
                    p["rss_mb"],
                    p["pss_mb"],
                    p["uss_mb"],
                ]
            )
        if med:
            rows.append([key, "**whole stack** (`qspm up` → ready file)", med["stack_ready_s"], "", "", "", ""])
    table = _md_table(
        ["run (median)", "process", "start → ready s (all at once)", "restarted alone s", "RSS MB", "PSS MB", "USS MB"],
        rows,
    )
    warm = out["rows"].get("warm_1_planner", {}).get("median") or {}
    planner = warm.get("processes", {}).get("planner", {})
    return {
        "stack_ready_warm_s": warm.get("stack_ready_s"),
        "planner_ready_warm_s": planner.get("alone_start_to_ready_s"),
    }, table


def fresh_environment(home: Path, **extra: str) -> dict[str, str]:
    """The environment of a new user: a HOME of its own, none of this shell's QSPM_*, NUMBA_*
    or XDG_* settings nor its virtual environment; pip's download cache kept (not ours)."""
    env = {
        k: v for k, v in os.environ.items() if not k.startswith(("QSPM_", "NUMBA_", "XDG_", "PYTEST", "VIRTUAL_ENV"))
    }
    env.update(
        HOME=str(home), PIP_CACHE_DIR=os.environ.get("PIP_CACHE_DIR") or str(Path.home() / ".cache" / "pip"), **extra
    )
    env["PATH"] = os.pathsep.join(p for p in env.get("PATH", "").split(os.pathsep) if ".venv" not in p)
    return env


def fresh_clone_run(timeout_s: float = 1800) -> tuple[dict, str]:
    """`./run` on a fresh clone of the committed HEAD, from nothing: a HOME of its own, no
    numba or aspect cache, none of this shell's QSPM_* settings (pip's download cache kept)."""
    work = Path(tempfile.mkdtemp(prefix="qspm-fresh-report-"))
    try:
        clone, home = work / "qspm", work / "home"
        home.mkdir()
        subprocess.run(["git", "clone", "--quiet", str(ROOT), str(clone)], check=True, timeout=300)
        t0 = time.monotonic()
        env = fresh_environment(home, QSPM_PORT="17491")  # not 7447: a user's own stack may be there
        done = subprocess.run(["./run"], cwd=clone, env=env, capture_output=True, text=True, timeout=timeout_s)
        seconds = round(time.monotonic() - t0, 1)
        out = done.stdout + done.stderr
        steps = next((line for line in out.splitlines() if line.startswith("qspm warm: ")), "")
        row = [
            [
                "`./run` on a fresh clone, first time",
                "ok" if done.returncode == 0 else f"exit {done.returncode}",
                seconds,
            ]
        ]
        return {"fresh_clone_run_s": seconds, "fresh_ok": done.returncode == 0}, _md_table(
            ["what", "outcome", "seconds"], row
        ) + (f"\n\n`{steps}`" if steps else "")
    finally:
        shutil.rmtree(work, ignore_errors=True)


def replace_section(text: str, name: str, body: str) -> str:
    """The text with the block between `<!-- bench:NAME -->` and `<!-- /bench:NAME -->` replaced."""
    pattern = re.compile(rf"(<!-- bench:{re.escape(name)} -->\n).*?(\n<!-- /bench:{re.escape(name)} -->)", re.S)
    if not pattern.search(text):
        raise CliError("INVALID_REQUEST", f"the page has no <!-- bench:{name} --> ... <!-- /bench:{name} --> section")
    return pattern.sub(lambda m: m.group(1) + body + m.group(2), text)


FIGURES = (
    ("fresh_clone_run_s", "`./run` on a fresh clone, first time", "s"),
    ("stack_ready_warm_s", "`qspm up` to every service ready, warm", "s"),
    ("planner_ready_warm_s", "planner service restarted alone to ready, warm", "s"),
    ("rrt_over_ours_p50", "Ex1: RRT-Connect time / ours, per query, p50", "×"),
    ("plan_rtt_p50_ms", "plan round trip through the router, p50", "ms"),
    ("estop_p99_ms", "e-stop put → quick stop on every drive, p99", "ms"),
)


def figures_table(figures: dict, when: str) -> str:
    rows = [[label, f"{figures[k]} {unit}"] for k, label, unit in FIGURES if figures.get(k) is not None]
    where = "how each is measured: docs/benchmarks.md"
    return _md_table(["figure", "value"], rows) + f"\n\n_Last rewritten {when} by `qspm bench report`; {where}._"


def cmd_report(ctx: Context, args: argparse.Namespace) -> int:
    from qspm.bench.paper import machine_info

    only = ALL if not args.only else tuple(x.strip() for x in args.only.split(","))
    unknown = sorted(set(only) - set(ALL))
    if unknown:
        raise CliError("INVALID_REQUEST", f"--only: unknown benchmarks {unknown}; known: {', '.join(ALL)}")
    page, readme = Path(args.page), Path(args.readme) if args.readme else None
    if not page.is_file():
        raise CliError("INVALID_REQUEST", f"no page {page}")
    size = {k: v[1 if args.quick else 0] for k, v in SIZES.items()}
    runs: dict[str, Callable[[], tuple[dict, str]]] = {
        "ex1": lambda: _planner_bench(ctx, "ex1", size["ex1"], "length", headline=True),
        "ex2": lambda: _planner_bench(ctx, "ex2", size["ex2"], "length"),
        "time": lambda: _planner_bench(ctx, "ex1", size["time"], "time"),
        "latency": lambda: _latency(args.port, size["latency"]),
        "ex3": lambda: _ex3(args.port),
        "startup": lambda: _startup(args.port, size["startup"], args.quick),
        "fresh": fresh_clone_run,
    }
    when = datetime.date.today().isoformat()
    machine = machine_info()
    versions = machine["versions"]
    how = "qspm bench report" + (" --quick" if args.quick else "")
    note = (
        f"_{when}, {machine['cores']} cores, Python {machine['python']}, numba {versions.get('numba')}, "
        f"eclipse-zenoh {versions.get('eclipse-zenoh')}; `{how}`._"
    )
    text = page.read_text()
    figures: dict = {}
    for name in only:
        if not ctx.quiet:
            print(f"qspm bench report: {name} ...", flush=True, file=sys.stderr)
        got, body = runs[name]()
        figures.update(got)
        text = replace_section(text, name, f"{body}\n\n{note}")
    page.write_text(text)
    written = [str(page)]
    if readme is not None:
        old = readme.read_text()
        found = re.search(r"(<!-- figures -->\n).*?(\n<!-- /figures -->)", old, re.S)
        if not found:
            raise CliError("INVALID_REQUEST", f"{readme} has no <!-- figures --> ... <!-- /figures --> section")
        merged = {**_figures_in(old), **figures}
        table = figures_table(merged, when)
        readme.write_text(old[: found.start()] + found.group(1) + table + found.group(2) + old[found.end() :])
        written.append(str(readme))
    out = {"ok": True, "ran": list(only), "figures": figures, "files": written, "machine": machine}
    emit(args, out, f"qspm bench report: {', '.join(only)} -> {', '.join(written)}\n{json.dumps(figures)}")
    return EXIT_OK if all(v is not False for v in figures.values()) else EXIT_FAILED


def _figures_in(readme: str) -> dict:
    """The figures the README's table holds now, so a partial report keeps the others."""
    out = {}
    for key, label, unit in FIGURES:
        m = re.search(rf"\| {re.escape(label)} \| ([0-9.]+) {re.escape(unit)} \|", readme)
        if m:
            out[key] = float(m.group(1))
    return out
