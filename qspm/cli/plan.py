"""`qspm plan`: a certified path, in-process or from the planner service (`--remote`)."""

from __future__ import annotations

import argparse
import math

import numpy as np

from qspm.cli.common import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_OK, CliError, Context, add_json, emit, finite_triple
from qspm.cli.stack import add_client_flags
from schemas.names import MAX_PLAN_TIMEOUT_S, METRICS, PATH_PLANNERS, PLANNERS


def cmd_plan(ctx: Context, args: argparse.Namespace) -> int:
    """One plan, in-process or from the planner service: the same reply either way."""
    from schemas.messages import PlanRequestMsg

    q0 = np.radians(finite_triple(args.from_q, "--from")).tolist()
    qf = None if args.to is None else np.radians(finite_triple(args.to, "--to")).tolist()
    if not 0 < args.timeout <= MAX_PLAN_TIMEOUT_S:
        raise CliError("INVALID_REQUEST", f"--timeout must be in (0, {MAX_PLAN_TIMEOUT_S:g}] seconds")
    req = PlanRequestMsg(q0=q0, qf=qf, planner=args.planner, metric=args.metric, timeout=args.timeout, seed=args.seed)
    reply, extra = _plan_remote(args, req) if args.remote else _plan_here(ctx, req)
    out = {**shown(reply), **extra}
    if reply.ok:
        c = out["certificate"]
        text = (
            f"{reply.morphology} path, {out['length_deg']:.4f} deg long, {len(reply.waypoints)} waypoints "
            f"(search {reply.search_ms:.3f} ms, certify {reply.certify_ms:.3f} ms; {c['samples']} exact samples, "
            f"clearance >= {c['continuous_clearance_mm']:.3f} mm)"
            + (f", round trip {extra['rtt_ms']} ms" if "rtt_ms" in extra else "")
            + ":\n"
            + "\n".join(f"  {w}" for w in out["waypoints_deg"])
        )
    else:
        text = f"qspm: error [{reply.error.code}]: {reply.error.message}"
    emit(args, out, text)
    if reply.ok:
        return EXIT_OK
    bad_input = ("INVALID_REQUEST", "START_OUTSIDE_ASPECT", "GOAL_OUTSIDE_ASPECT", "GOAL_NEAR_BOUNDARY")
    return EXIT_BAD_INPUT if reply.error.code in bad_input else EXIT_FAILED


def shown(reply) -> dict:
    """The reply as printed: every field of the wire message, with the angles also in degrees
    (the one place that converts; the reply itself is in radians)."""
    import msgspec

    out = msgspec.to_builtins(reply)
    out.pop("v", None)
    if reply.ok:
        out["waypoints_deg"] = np.round(np.degrees(reply.waypoints), 6).tolist()
        out["length_deg"] = round(math.degrees(reply.length), 6)
        out["length_linf_sum_deg"] = round(math.degrees(reply.length_linf_sum), 6)
        out["certificate"]["spacing_deg"] = round(math.degrees(reply.certificate.spacing), 6)
    elif reply.error.nearest_valid is not None:
        out["error"]["nearest_valid_deg"] = np.round(np.degrees(reply.error.nearest_valid), 4).tolist()
    return out


def _plan_here(ctx: Context, req) -> tuple[object, dict]:
    from motion.budget import planning_tube
    from planner.api import Planner, PlanRequest
    from qspm.cli.common import StderrProgress
    from services.config import load_config, load_device_and_geometry

    # the planner service's own tube, so a local answer is the one a remote query gets
    planner = Planner(ctx.checker, ctx.aspect(), tube=planning_tube(load_device_and_geometry(load_config()).device))
    with StderrProgress(
        ctx.quiet, "compiling the planner's kernels (the first run after an install takes a while)", bar=False
    ):
        planner.compile_kernels()  # before the request's deadline starts: compilation never times it out
    res = planner.plan(PlanRequest.of(req, req.q0))
    return res.reply(), {"remote": False}


def _plan_remote(args: argparse.Namespace, req) -> tuple[object, dict]:
    import time

    from qspm.cli.stack import client_config, open_client
    from schemas.messages import ErrorReply, PlanReply
    from services import client
    from services.keys import Keys

    cfg = client_config(args)
    with open_client(cfg) as session:
        t0 = time.perf_counter()
        rep = client.plan(session, Keys(cfg.dev), req)
        rtt = (time.perf_counter() - t0) * 1e3
    reply = rep if isinstance(rep, PlanReply) else ErrorReply(error=rep)
    return reply, {"remote": True, "rtt_ms": round(rtt, 3)}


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
