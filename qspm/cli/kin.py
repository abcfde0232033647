"""`qspm kin ik|fk|jac` and `qspm check`: kinematics and validity of single states."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from typing import Any

import numpy as np

from qspm.cli.common import EXIT_FAILED, EXIT_OK, CliError, Context, Parser, add_json, deg, emit, finite_triple


def cmd_kin_ik(ctx: Context, args: argparse.Namespace) -> int:
    pose = np.radians(finite_triple(args.pose, "--pose"))
    if args.mode is not None and not 1 <= args.mode <= 8:
        raise CliError("INVALID_REQUEST", f"--mode must be 1..8, got {args.mode}")
    kin = ctx.kin
    r = kin.platform_from_pose(pose[None])
    qs = kin.ik_platform(r)[0]
    modes = range(1, 9) if args.mode is None else [args.mode]
    sols = []
    for m in modes:
        q = qs[m - 1]
        if not np.all(np.isfinite(q)):
            continue
        eta = float(kin.eta(q[None], r)[0])
        sols.append({"mode": m, "q": deg(q), "theta2c": deg(float(kin.theta2c(q[None], r)[0])), "eta": round(eta, 6)})
    ok = bool(sols)
    payload: dict[str, Any] = {"ok": ok, "solutions": sols}
    if not ok:
        payload["error"] = {
            "code": "NO_SOLUTION",
            "message": "no inverse-kinematics solution for this pose in the requested mode(s)",
        }
    lines = [f"m{s['mode']}: Q = {s['q']} deg, theta2C = {s['theta2c']} deg, eta = {s['eta']}" for s in sols]
    emit(args, payload, "\n".join(lines) or payload["error"]["message"])
    return EXIT_OK if ok else EXIT_FAILED


def cmd_kin_fk(ctx: Context, args: argparse.Namespace) -> int:
    q = np.radians(finite_triple(args.q, "--q"))
    kin = ctx.kin
    if args.theta2c is not None and args.mode is not None:
        raise CliError("INVALID_REQUEST", "give either --theta2c or --mode, not both")
    if args.theta2c is not None:
        if not math.isfinite(args.theta2c):
            raise CliError("INVALID_REQUEST", "--theta2c must be finite")
        r, resid = kin.fk_theta2c(q[None], np.radians([args.theta2c]))  # in the operating mode
        r = r[0]
        if resid[0] > 1e-3:
            raise CliError("NO_SOLUTION", f"the readings do not close the loop (residual {resid[0]:.2e})", EXIT_FAILED)
    else:
        mode = args.mode if args.mode is not None else ctx.geometry.operating_mode
        if not 1 <= mode <= 8:
            raise CliError("INVALID_REQUEST", f"--mode must be 1..8, got {mode}")
        sol = kin.fk_mode(q, mode)
        if sol is None:
            raise CliError(
                "NO_SOLUTION", f"no assembly of the platform in mode m{mode} for these joint values", EXIT_FAILED
            )
        r = sol.rotation
    pose = kin.pose(r[None])[0]
    payload = {
        "ok": True,
        "pose": deg(pose),
        "pose_relative": deg(kin.relative_pose(pose)),
        "mode": int(kin.modes(q[None], r[None])[0]),
        "eta": round(float(kin.eta(q[None], r[None])[0]), 6),
        "theta2c": deg(float(kin.theta2c(q[None], r[None])[0])),
    }
    emit(
        args,
        payload,
        f"P = {payload['pose']} deg (P_r = {payload['pose_relative']}), mode m{payload['mode']}, eta = {payload['eta']}",
    )
    return EXIT_OK


def cmd_kin_jac(ctx: Context, args: argparse.Namespace) -> int:
    q = np.radians(finite_triple(args.q, "--q"))
    sol = ctx.kin.fk_mode(q, ctx.geometry.operating_mode)
    if sol is None:
        raise CliError("NO_SOLUTION", f"no assembly in the operating mode m{ctx.geometry.operating_mode}", EXIT_FAILED)
    j = ctx.kin.jacobian(q[None], sol.rotation[None])[0]
    payload = {"ok": True, "J": np.round(j, 9).tolist(), "eta": round(sol.eta, 6), "mode": sol.mode}
    emit(
        args,
        payload,
        "J =\n" + "\n".join("  " + " ".join(f"{x:+.6f}" for x in row) for row in j) + f"\neta = {sol.eta:.6f}",
    )
    return EXIT_OK


# ----- check ---------------------------------------------------------------------------------
def _check_one(ctx: Context, q_deg: Sequence[float]) -> dict:
    q = np.radians(finite_triple(q_deg, "q"))
    aspect = ctx.aspect()
    seed, found = aspect.seeds(q[None])
    rep = ctx.checker.check(q, seed=seed[0] if found[0] else None)
    in_aspect = bool(rep.valid and aspect.touches(q[None])[0])  # valid and connected at the grid's resolution
    return {
        "ok": True,
        "q": deg(q),
        "valid": rep.valid,
        "in_aspect": in_aspect,
        "reasons": rep.reasons,
        "eta": round(rep.eta, 6),
        "clearance_mm": None if not math.isfinite(rep.clearance_mm) else round(rep.clearance_mm, 4),
        "closest_pair": list(rep.closest_pair) if rep.closest_pair else None,
        "mode": rep.mode,
        "pose": None if rep.pose is None else deg(rep.pose),
    }


def cmd_check(ctx: Context, args: argparse.Namespace) -> int:
    if args.stdin == (args.q is not None):
        raise CliError("INVALID_REQUEST", "give exactly one of --q A B C or --stdin")
    if not args.stdin:
        res = _check_one(ctx, args.q)
        verdict = (
            "valid, in A3"
            if res["in_aspect"]
            else ("valid, outside A3" if res["valid"] else "INVALID: " + ", ".join(res["reasons"]))
        )
        emit(args, res, f"Q = {res['q']} deg: {verdict} (eta = {res['eta']}, clearance = {res['clearance_mm']} mm)")
        return EXIT_OK
    ctx.aspect()  # build before streaming, so the first answer is not delayed mid-stream
    for n, line in enumerate(sys.stdin, start=1):
        line = line.strip()
        if not line:
            continue
        try:
            values = json.loads(line)
            if (
                not isinstance(values, list)
                or len(values) != 3
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
            ):
                raise CliError("INVALID_REQUEST", "expected a JSON array of three numbers [a, b, c] in degrees")
            out = _check_one(ctx, values)
        except json.JSONDecodeError as exc:
            out = {"ok": False, "line": n, "error": {"code": "INVALID_REQUEST", "message": f"not JSON: {exc.msg}"}}
        except CliError as exc:
            out = {"ok": False, "line": n, "error": {"code": exc.code, "message": exc.message}}
        print(json.dumps(out), flush=True)
    return EXIT_OK


def register(sub) -> None:
    kin = sub.add_parser("kin", help="kinematics: ik, fk, jac")
    ksub = kin.add_subparsers(dest="kin_command", required=True, parser_class=Parser)
    ik = ksub.add_parser("ik", help="inverse kinematics of a ZXZ pose")
    ik.add_argument("--pose", nargs=3, type=float, required=True, metavar=("PSI", "THETA", "PHI"))
    ik.add_argument("--mode", type=int, help="only this working mode (1..8)")
    add_json(ik)
    ik.set_defaults(func=cmd_kin_ik)
    fk = ksub.add_parser("fk", help="forward kinematics of joint values")
    fk.add_argument("--q", nargs=3, type=float, required=True, metavar=("A", "B", "C"))
    fk.add_argument("--theta2c", type=float, help="passive encoder theta_2C: unique solution")
    fk.add_argument("--mode", type=int, help="working mode of the solution (default: the operating mode)")
    add_json(fk)
    fk.set_defaults(func=cmd_kin_fk)
    jac = ksub.add_parser("jac", help="Jacobian and dexterity eta in the operating mode")
    jac.add_argument("--q", nargs=3, type=float, required=True, metavar=("A", "B", "C"))
    add_json(jac)
    jac.set_defaults(func=cmd_kin_jac)

    chk = sub.add_parser("check", help="validity of joint states (one, or a JSON array per stdin line)")
    chk.add_argument("--q", nargs=3, type=float, metavar=("A", "B", "C"))
    chk.add_argument("--stdin", action="store_true", help="read [a, b, c] per line, write one JSON result per line")
    add_json(chk)
    chk.set_defaults(func=cmd_check)
