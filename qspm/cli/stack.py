"""`qspm up|reset|status|record`: the running system and its clients (services/client.py)."""

from __future__ import annotations

import argparse
import math
import os
import sys

import numpy as np

from qspm.cli.common import EXIT_FAILED, EXIT_OK, CliError, Context, add_json, emit, finite_triple


def add_client_flags(sp: argparse.ArgumentParser) -> None:
    """How a client finds the stack: the flags the services take (services/runtime.py)."""
    from services.config import add_zenoh_flags  # no Zenoh import: the parser is built for every command

    add_zenoh_flags(sp)


def client_config(args: argparse.Namespace):
    from schemas.fields import FieldError
    from services.config import config_from_args

    try:
        return config_from_args(args)
    except FieldError as exc:
        raise CliError("CONFIG_ERROR", str(exc)) from None


def open_client(cfg, wait_s: float = 0.0):
    """A session to the stack's router, or a structured error when none answers."""
    import zenoh

    from services import client

    try:
        return client.open_session(cfg, wait_s)
    except zenoh.ZError as exc:
        raise CliError("NO_ROUTER", f"no Zenoh router at {', '.join(cfg.zenoh.connect)} ({exc})", EXIT_FAILED) from None


def cmd_up(ctx: Context, args: argparse.Namespace) -> int:
    from pathlib import Path

    from schemas.fields import FieldError
    from services.stack import up

    start = list(finite_triple(args.start, "--start")) if args.start else None
    if args.reset_rate is not None:
        from services.router import check_reset_rate  # the router's own check, before anything starts

        try:
            check_reset_rate(args.reset_rate)
        except ValueError as exc:
            raise CliError("INVALID_REQUEST", str(exc)) from None
    if not (math.isfinite(args.stall) and args.stall > 0):
        raise CliError("INVALID_REQUEST", "--stall must be a positive number of seconds")
    if not 1 <= args.planners <= 8:
        raise CliError("INVALID_REQUEST", "--planners must be in [1, 8]")
    if args.viz is not None and not 0 <= args.viz <= 65535:
        raise CliError("INVALID_REQUEST", "--viz PORT must be in [0, 65535]")
    geometry = ctx.geometry_path  # `qspm --geometry X up`: every process loads X

    def progress(line: str) -> None:
        if not ctx.quiet:
            print(line, file=sys.stderr, flush=True)

    try:
        return up(
            start,
            port=args.port,
            config=args.config,
            record=Path(args.record) if args.record else None,
            device=args.device or os.environ.get("QSPM_DEVICE"),
            geometry=geometry,
            insecure=args.insecure,
            reset_rate_hz=args.reset_rate,
            progress=progress,
            stall_s=args.stall,
            ready_file=Path(args.ready_file) if args.ready_file else None,
            planners=args.planners,
            hand=Path(args.hand) if args.hand else None,
            viz_port=args.viz,
        )
    except FieldError as exc:
        raise CliError("CONFIG_ERROR", str(exc)) from None


def reset_summary(outcome, strategy: str, timeout: float) -> dict:
    """A reset outcome (services.client.ResetOutcome) as the CLI's JSON, degrees."""
    st = outcome.final
    if st is None or st.phase not in ("done", "failed", "aborted"):
        return {
            "ok": False,
            "request_id": outcome.request_id,
            "phases": outcome.phases,
            "error": {"code": "TIMEOUT", "message": f"no outcome in {timeout} s"},
        }
    out = {
        "ok": st.phase == "done",
        "request_id": outcome.request_id,
        "phases": outcome.phases,
        "strategy": st.strategy or strategy,
        "morphology": st.morphology,
        "duration_s": None if st.duration_s is None else round(st.duration_s, 3),
        "wall_s": round(outcome.wall_s, 3),
        "final_error_deg": None if st.final_error is None else np.round(np.degrees(st.final_error), 4).tolist(),
        "tube_deviation_deg": None if st.tube_deviation is None else round(math.degrees(st.tube_deviation), 4),
        "path_deg": None if st.path is None else np.round(np.degrees(st.path), 4).tolist(),
    }
    if st.notice:
        out["notice"] = st.notice
    if st.error is not None:
        out["error"] = {"code": st.error.code, "message": st.error.message}
    return out


def cmd_reset(ctx: Context, args: argparse.Namespace) -> int:
    from services import client
    from services.keys import Keys

    target = None if args.to is None else np.radians(finite_triple(args.to, "--to")).tolist()
    cfg = client_config(args)
    with open_client(cfg) as session:
        outcome = client.reset_and_wait(session, Keys(cfg.dev), target, args.strategy, args.timeout, metric=args.metric)
    out = reset_summary(outcome, args.strategy, args.timeout)
    if out["ok"]:
        text = (
            f"reset {out['request_id']}: {' -> '.join(out['phases'])}; {out['morphology']} path, {out['strategy']}, "
            f"{out['duration_s']} s, final error {out['final_error_deg']} deg"
        )
    else:
        text = f"reset {out['request_id']} {out['phases'][-1] if out['phases'] else 'no answer'}: {out.get('error')}"
    emit(args, out, text)
    return EXIT_OK if out["ok"] else EXIT_FAILED


def cmd_status(ctx: Context, args: argparse.Namespace) -> int:
    from services import client
    from services.keys import Keys
    from services.stack import SERVICES

    cfg = client_config(args)
    keys = Keys(cfg.dev)
    with open_client(cfg, args.wait) as session:
        if args.wait:
            client.wait_ready(session, keys, SERVICES, timeout=args.wait)
        st = client.status(session, keys)
    mot, enc = st.motors, st.encoders
    missing = sorted(set(SERVICES) - set(st.services))
    out = {
        "ok": not missing,
        "device": cfg.dev,
        "services": st.services,
        "missing": missing,
        "motors": None
        if mot is None
        else {
            "state": mot.state,
            "control": mot.control,
            "is_busy": mot.is_busy,
            "last_error": None if mot.last_error is None else mot.last_error.code,
        },
        "q_deg": None if enc is None else np.round(np.degrees(enc.q), 3).tolist(),
    }
    emit(args, out, "\n".join(f"{k}: {v}" for k, v in out.items() if k != "ok"))
    return EXIT_OK if out["ok"] else EXIT_FAILED


def cmd_record(ctx: Context, args: argparse.Namespace) -> int:
    from pathlib import Path

    from qspm.recordings import plot, recover, scene, to_csv

    try:
        if args.action == "scene":
            from planner.aspect import load_cached

            aspect = load_cached(ctx.geometry)
            if args.png:
                from qspm.cli.common import need_bench_extra

                need_bench_extra("qspm record scene --png")
            png = Path(args.png) if args.png else None
            out = scene(Path(args.file), Path(args.out) if args.out else None, ctx.geometry, aspect, png)
            emit(
                args,
                out,
                f"wrote {out['file']}: the recording's {out['messages']} messages and the scene drawn from them"
                + ("" if out["boundary"] else " (no A3 boundary: no aspect cache yet; `qspm warm` builds it)")
                + (f"; its last state drawn in {out['png']}" if out["png"] else ""),
            )
            return EXIT_OK
        if args.action == "recover":
            out = recover(Path(args.file), Path(args.out) if args.out else None)
            emit(
                args,
                out,
                f"wrote {out['file']}: {out['messages']} messages on {out['channels']} channels over "
                f"{out['seconds']} s" + ("" if not out["was_finished"] else " (the file was already finished)"),
            )
            return EXIT_OK
        if args.action == "plot":
            from qspm.cli.common import need_bench_extra

            need_bench_extra("qspm record plot")
            files = [
                plot(
                    Path(args.file),
                    Path(args.out) if (args.out or "").endswith(".png") else Path(args.out or ".") / "recording.png",
                )
            ]
        else:
            files = to_csv(Path(args.file), Path(args.out or "qspm-csv"))
    except (OSError, ValueError) as exc:
        raise CliError("INVALID_REQUEST", f"cannot {args.action} {args.file}: {exc}") from None
    emit(args, {"ok": True, "files": [str(f) for f in files]}, "wrote " + ", ".join(str(f) for f in files))
    return EXIT_OK


def _register_up(sub) -> None:
    """`qspm up` and its flags."""
    upp = sub.add_parser(
        "up", help="router + simulated device + all services on 127.0.0.1 until Ctrl-C (mutual TLS by default)"
    )
    upp.add_argument("--start", nargs=3, type=float, metavar=("A", "B", "C"), help="simulated start pose (default Q_C)")
    upp.add_argument("--port", type=int, default=7447, help="router TCP port on 127.0.0.1")
    upp.add_argument("--config", help="stack TOML")
    upp.add_argument(
        "--device", metavar="FILE", help="device config TOML for the simulator and every service (env QSPM_DEVICE)"
    )
    upp.add_argument("--record", metavar="FILE", help="MCAP file for the recorder")
    upp.add_argument(
        "--hand",
        metavar="FILE",
        help="the simulated device's hand script (qspm sim --hand): pushes on the handle, for tests and benchmarks",
    )
    upp.add_argument(
        "--reset-rate",
        type=float,
        metavar="HZ",
        help="a flood guard at the router: reset requests per second let through from each client "
        "session, dropped unanswered beyond (default 0: off; the orchestrator admits per client "
        "and answers every refusal RATE_LIMITED)",
    )
    upp.add_argument(
        "--ready-file",
        metavar="FILE",
        help="once every service is ready, write the `running` JSON line here (removed when the stack stops)",
    )
    upp.add_argument(
        "--viz",
        type=int,
        nargs="?",
        const=8765,
        metavar="PORT",
        help="also the viz service (qspm-viz): Foxglove connects to ws://127.0.0.1:PORT (default 8765)",
    )
    upp.add_argument(
        "--planners", type=int, default=1, metavar="N", help="planner service replicas on this host (default 1)"
    )
    upp.add_argument(
        "--stall",
        type=float,
        default=120.0,
        metavar="S",
        help="give up when a starting service shows no progress in its log for S seconds (default 120)",
    )
    upp.add_argument(
        "--insecure",
        action="store_true",
        help="plain TCP, no authentication, no access control (local development only)",
    )
    upp.set_defaults(func=cmd_up, json=False)


def register(sub) -> None:
    _register_up(sub)

    rs = sub.add_parser("reset", help="reset the device (to Q_C, or --to a point of A3) and wait for the outcome")
    rs.add_argument("--to", nargs=3, type=float, metavar=("A", "B", "C"))
    rs.add_argument("--strategy", choices=("paper", "synchronized", "smooth"), default="paper")
    rs.add_argument(
        "--metric", choices=("time", "length"), default="time", help="minimise motion time (default) or length"
    )
    rs.add_argument("--timeout", type=float, default=120.0)
    add_client_flags(rs)
    add_json(rs)
    rs.set_defaults(func=cmd_reset)

    stp = sub.add_parser("status", help="which services are alive, motor state, measured joints")
    stp.add_argument(
        "--wait", type=float, default=0.0, metavar="S", help="first wait up to S seconds for every service"
    )
    add_client_flags(stp)
    add_json(stp)
    stp.set_defaults(func=cmd_status)

    rec = sub.add_parser(
        "record",
        help="recordings: csv FILE --out DIR, plot FILE --out PNG, recover FILE [--out FILE] (an unfinished one), "
        "scene FILE [--out FILE] (the viz service's 3D channels added, for Foxglove)",
    )
    rec.add_argument("action", choices=("csv", "plot", "recover", "scene"))
    rec.add_argument("file")
    rec.add_argument(
        "--out",
        help="csv: a folder (default qspm-csv); plot: a PNG or folder; recover: a file (default: in place); "
        "scene: a file (default FILE-scene.mcap)",
    )
    rec.add_argument("--png", metavar="PNG", help="scene: also a still of the scene's last state (matplotlib)")
    add_json(rec)
    rec.set_defaults(func=cmd_record)
