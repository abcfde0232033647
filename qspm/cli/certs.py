"""`qspm certs init DIR`: a lab CA and a key and certificate per service, operator and observer."""

from __future__ import annotations

import argparse

from qspm.cli.common import EXIT_OK, CliError, Context, add_json, emit


def _names(text: str) -> list[str]:
    return [n.strip() for n in text.split(",") if n.strip()]


def cmd_certs(ctx: Context, args: argparse.Namespace) -> int:
    from pathlib import Path

    from services import certs

    if not 1 <= args.days <= 3650:
        raise CliError("INVALID_REQUEST", "--days must be in [1, 3650]")
    try:
        out = certs.init(
            Path(args.dir), _names(args.operators), _names(args.observers), _names(args.hosts), args.days, args.force
        )
    except FileExistsError as exc:
        raise CliError("EXISTS", str(exc)) from None
    except ValueError as exc:
        raise CliError("INVALID_REQUEST", str(exc)) from None
    lines = [f"CA: {out['ca']} (its key {out['ca_key']}: keep it off the lab machines)"]
    lines.append(f"access control: {out['access_control']} (the router's; deny by default, allow per role)")
    lines += [f"{p['role']:<13}{p['name']:<22}{p['certificate']}" for p in out["principals"]]
    emit(args, out, "\n".join(lines))
    return EXIT_OK


def register(sub) -> None:
    c = sub.add_parser("certs", help="certificates for Zenoh over TLS: a lab CA and one per service and person")
    c.add_argument("action", choices=("init",))
    c.add_argument("dir", help="where to write them (keys 0600)")
    c.add_argument(
        "--operators", default="local", help="operator names, comma-separated (CN operator-NAME; default: local)"
    )
    c.add_argument(
        "--observers", default="local", help="comma-separated observer names (CN observer-NAME; default: local)"
    )
    c.add_argument(
        "--hosts",
        default="localhost,127.0.0.1,router",
        help="names and addresses in the router's certificate (what clients dial)",
    )
    c.add_argument("--days", type=int, default=825, help="validity")
    c.add_argument("--force", action="store_true", help="replace existing files")
    add_json(c)
    c.set_defaults(func=cmd_certs)
