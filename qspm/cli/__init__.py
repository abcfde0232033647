"""The `qspm` command line: degrees in, degrees out; `--json` for machines.

One module per command group (kin/check, aspect, plan, bench, device, stack); each adds its
subcommands with `register(sub)`. Every failure is a structured error
({"ok": false, "error": {"code", "message"}}) and a non-zero exit, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence

from qspm.cli import aspect, bench, certs, device, fuzz, kin, plan, stack, warm
from qspm.cli.common import CliError, Context, Parser

GROUPS = (kin, aspect, plan, bench, device, stack, fuzz, certs, warm)


def build_parser() -> argparse.ArgumentParser:
    p = Parser(
        prog="qspm", description="Control software of the Quasi-Spherical Parallel Manipulator (angles in degrees)."
    )
    p.add_argument(
        "--geometry", metavar="FILE", help="geometry TOML (default: the built-in stand-in; env QSPM_GEOMETRY)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress output on stderr")
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)
    for group in GROUPS:
        group.register(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    want_json = "--json" in argv
    try:
        args = build_parser().parse_args(argv)
        if not hasattr(args, "json"):
            args.json = want_json
        ctx = Context(args.geometry or os.environ.get("QSPM_GEOMETRY") or None, args.quiet)
        return int(args.func(ctx, args))
    except CliError as exc:
        payload = {"ok": False, "error": {"code": exc.code, "message": exc.message}}
        if want_json:
            print(json.dumps(payload))
        else:
            print(f"qspm: error [{exc.code}]: {exc.message}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        return 130
