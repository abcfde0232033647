"""`qspm plan`: a certified path, in-process or from the planner service (`--remote`)."""

from __future__ import annotations

import argparse
import math

import numpy as np

from planner.names import METRICS, PATH_PLANNERS, PLANNERS
from qspm.cli.common import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_OK, CliError, Context, add_json, emit, finite_triple
from qspm.cli.stack import add_client_flags


def _planner(ctx: Context):
    from planner.api import Planner

    return Planner(ctx.checker, ctx.aspect())


def cmd_plan(ctx: Context, args: argparse.Namespace) -> int:
    from planner.api import PlanRequest

    if args.remote:
        return cmd_plan_remote(ctx, args)
    q0 = np.radians(finite_triple(args.from_q, "--from"))
    qf = None if args.to is None else np.radians(finite_triple(args.to, "--to"))
    planner = _planner(ctx)
    from qspm.cli.common import StderrProgress

    with StderrProgress(ctx.quiet, "compiling the planner's kernels (the first run after an install takes a while)", bar=False):
        planner.compile_kernels()  # before the request's deadline starts: compilation never times it out
    res = planner.plan(PlanRequest(q0, qf, planner=args.planner, metric=args.metric, timeout=args.timeout, seed=args.seed))
    out = res.as_dict()
    if res.ok:
        text = (
            f"{res.morphology} path, {out['length_deg']} deg long, {len(res.waypoints)} waypoints "
            f"(search {out['plan_ms']['search']} ms, certify {out['plan_ms']['certify']} ms):\n"
            + "\n".join(f"  {w}" for w in out["waypoints"])
        )
    else:
        text = f"qspm: error [{out['error']['code']}]: {out['error']['message']}"
    emit(args, out, text)
    if not res.ok:
        return (
            EXIT_BAD_INPUT
            if res.error.code in ("INVALID_REQUEST", "START_OUTSIDE_ASPECT", "GOAL_OUTSIDE_ASPECT")
            else EXIT_FAILED
        )
    return EXIT_OK


def cmd_plan_remote(ctx: Context, args: argparse.Namespace) -> int:
    import time

    from qspm.cli.stack import client_config, open_client
    from schemas.messages import PlanReply, PlanRequestMsg
    from services import client
    from services.keys import Keys

    q0 = np.radians(finite_triple(args.from_q, "--from")).tolist()
    qf = None if args.to is None else np.radians(finite_triple(args.to, "--to")).tolist()
    if not 0 < args.timeout <= 60:
        raise CliError("INVALID_REQUEST", "--timeout must be in (0, 60] seconds")
    req = PlanRequestMsg(q0=q0, qf=qf, planner=args.planner, metric=args.metric, timeout=args.timeout, seed=args.seed)
    cfg = client_config(args)
    with open_client(cfg) as session:
        t0 = time.perf_counter()
        rep = client.plan(session, Keys(cfg.dev), req)
        rtt = (time.perf_counter() - t0) * 1e3
    if not isinstance(rep, PlanReply):
        raise CliError(rep.code, rep.message, EXIT_FAILED)
    out = {"ok": True, "waypoints": np.round(np.degrees(rep.waypoints), 6).tolist(), "morphology": rep.morphology,
           "length_deg": round(math.degrees(rep.length), 4), "plan_ms": {"search": rep.search_ms, "certify": rep.certify_ms,
           "total": rep.wall_ms}, "rtt_ms": round(rtt, 3), "remote": True}  # fmt: skip
    emit(args, out, f"{rep.morphology} path, {out['length_deg']} deg, rtt {out['rtt_ms']} ms: {out['waypoints']}")
    return EXIT_OK


def register(sub) -> None:
    pl = sub.add_parser("plan", help="plan a certified joint path inside A3 (goal defaults to Q_C)")
    pl.add_argument("--from", dest="from_q", nargs=3, type=float, required=True, metavar=("A", "B", "C"))
    pl.add_argument("--to", nargs=3, type=float, metavar=("A", "B", "C"))
    pl.add_argument("--planner", default="auto", choices=PLANNERS, help="default auto: " + " -> ".join(PATH_PLANNERS))
    pl.add_argument("--metric", default="length", choices=METRICS, help="path length (the paper's) or motion time")
    pl.add_argument("--timeout", type=float, default=1.0, help="seconds (default 1)")
    pl.add_argument("--seed", type=int, help="RRT-Connect random seed (default: derived from the query)")
    pl.add_argument("--remote", action="store_true", help="ask the planner service over Zenoh")
    add_client_flags(pl)
    add_json(pl)
    pl.set_defaults(func=cmd_plan)
