"""`qspm fuzz`: hostile messages on every input key of a stack it starts; no motion allowed."""

from __future__ import annotations

import argparse
from pathlib import Path

from qspm.cli.common import EXIT_FAILED, EXIT_OK, CliError, Context, add_json, emit


def cmd_fuzz(ctx: Context, args: argparse.Namespace) -> int:
    from planner.paper import TABLE1_DEG
    from qspm.fuzz.campaign import campaign
    from qspm.harness import Running

    if not 1 <= args.messages <= 10_000_000 or not 0 < args.rate <= 1e6:
        raise CliError("INVALID_REQUEST", "--messages must be in [1, 10 000 000] and --rate in (0, 1e6]")
    # The campaign runs its stack with no reset rate limit at the router, so every hostile
    # message reaches the decoders; the flood runs with the deployed one (services/router.py).
    if args.tls:  # the lab's certificates before the stack: this client presents them as it starts
        import os
        import sys

        from services.config import load_config
        from services.stack import ensure_certs

        if args.certs:
            os.environ["QSPM_CERTS"] = args.certs  # for this client and the stack it starts
        ensure_certs(Path(load_config().security.certs), lambda msg: print(msg, file=sys.stderr))
    running = Running(
        args.port,
        start_deg=list(TABLE1_DEG[0]),
        up_args=[] if args.flood else ["--reset-rate", "0"],
        insecure=not args.tls,
    )
    if args.flood:
        return _flood(args, running)
    with running as session:
        out = campaign(
            session,
            running.keys,
            n=args.messages,
            seed=args.seed,
            pids=running.info.get("pids"),
            rate=args.rate,
            replay=not args.no_replay,
        )
    out["router_reset_rate_per_s"] = 0  # off: every message reached a decoder
    text = (
        f"{out['messages']} messages in {out['send_s']} s ({out['rate_per_s']}/s); joints moved "
        f"{out['max_joint_motion_deg']} deg; liveliness lost {out['liveliness_lost']}; valid query after: "
        f"{out['valid_query_after']}; RSS before {out['rss_kib_before']} after {out['rss_kib_after']} KiB; "
        f"grew when sent again: {out['memory_growing'] if out['replayed'] else 'not sent again'}"
    )
    emit(args, out, ("ok: " if out["ok"] else "FAILED: ") + text)
    return EXIT_OK if out["ok"] else EXIT_FAILED


def _flood(args: argparse.Namespace, running) -> int:
    """--flood N: the burst against a reset, watched from a second client."""
    from qspm.fuzz.flood import flood
    from services import client

    with running:
        probe = client.open_session(running.cfg)  # a second client: the e-stop and the watch
        try:
            out = flood(
                running.cfg,
                probe,
                running.keys,
                Path(running.info["logs"]),
                n=args.flood,
                pids=running.info.get("pids"),
                estop=not args.no_estop,
                strategy=args.strategy,
            )
        finally:
            probe.close()
    emit(args, out, str(out))
    return EXIT_OK


def register(sub) -> None:
    fz = sub.add_parser("fuzz", help="fuzz a stack it starts: hostile messages on every input key, no motion allowed")
    fz.add_argument("--messages", type=int, default=100_000, help="how many (default 100 000; CI runs 5 000)")
    fz.add_argument("--seed", type=int, default=0)
    fz.add_argument("--rate", type=float, default=2000.0, help="messages per second")
    fz.add_argument(
        "--no-replay",
        action="store_true",
        help="send the messages once (by default twice: no service's memory may grow the second time)",
    )
    fz.add_argument(
        "--flood", type=int, metavar="N", help="instead: N valid reset requests in one burst while a reset runs"
    )
    fz.add_argument(
        "--no-estop",
        action="store_true",
        help="with --flood: no e-stop during the burst (the motor state's gaps are then the flood's alone)",
    )
    fz.add_argument(
        "--strategy",
        choices=("paper", "synchronized", "smooth"),
        default="paper",
        help="with --flood: how the reset the burst meets moves (default paper)",
    )
    fz.add_argument(
        "--tls",
        action="store_true",
        help="run that stack as deployed: mutual TLS and access control "
        "(certificates from --certs or QSPM_CERTS, made there if missing, as qspm up does)",
    )
    fz.add_argument("--certs", metavar="DIR", help="with --tls: the lab's certificates (qspm certs init)")
    fz.add_argument("--port", type=int, default=17472, help="router port of the stack it starts")
    add_json(fz)
    fz.set_defaults(func=cmd_fuzz)
