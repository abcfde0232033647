"""The `qspm` command line: degrees in, degrees out; `--json` for machines.

Every failure is a structured error ({"ok": false, "error": {"code", "message"}}) and a
non-zero exit, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from planner.geometry import GeometryError, load_geometry

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2


class CliError(Exception):
    """An expected failure reported to the user as a structured error."""

    def __init__(self, code: str, message: str, exit_code: int = EXIT_BAD_INPUT) -> None:
        super().__init__(message)
        self.code = code
        self.message = message
        self.exit_code = exit_code


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # argparse would print usage and exit(2)
        raise CliError("INVALID_REQUEST", f"{self.prog}: {message}")


def _deg(x: np.ndarray | float) -> Any:
    return np.round(np.degrees(x), 6).tolist()


def _finite_triple(values: Sequence[float], what: str) -> np.ndarray:
    arr = np.asarray(values, dtype=float)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise CliError("INVALID_REQUEST", f"{what} needs three finite numbers, got {list(values)}")
    return arr


def _emit(args: argparse.Namespace, payload: dict, text: str) -> None:
    if args.json:
        print(json.dumps(payload))
    else:
        print(text)


# ----- shared context -------------------------------------------------------------------
class Context:
    """Lazily built kinematics/checker/aspect for one geometry (no global state)."""

    def __init__(self, geometry_path: str | None, quiet: bool) -> None:
        try:
            self.geometry = load_geometry(geometry_path)
        except GeometryError as exc:
            raise CliError("GEOMETRY_ERROR", str(exc)) from None
        self.quiet = quiet
        self._checker = None
        self._aspect = None

    @property
    def checker(self):
        if self._checker is None:
            from planner.validity import ValidityChecker

            self._checker = ValidityChecker(self.geometry)
        return self._checker

    @property
    def kin(self):
        return self.checker.kin

    def aspect(self, rebuild: bool = False, resolution: float | None = None):
        if self._aspect is None or rebuild:
            from planner.aspect import load_or_build

            with _BuildProgress(self.quiet) as progress:
                self._aspect, self.aspect_built = load_or_build(self.checker, resolution, rebuild, progress.update)
        return self._aspect


class _BuildProgress:
    """A rich progress display on stderr while the aspect is flood-filled."""

    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet or not sys.stderr.isatty()
        self._progress = None

    def __enter__(self) -> _BuildProgress:
        if not self.quiet:
            from rich.console import Console
            from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

            self._progress = Progress(
                SpinnerColumn(),
                TextColumn("{task.description}"),
                TimeElapsedColumn(),
                console=Console(stderr=True),
                transient=True,
            )
            self._progress.start()
            self._task = self._progress.add_task("building aspect A3", total=None)
        return self

    def update(self, wave: int, evaluated: int, valid: int) -> None:
        if self._progress is not None:
            self._progress.update(
                self._task, description=f"building aspect A3: wavefront {wave}, {evaluated:,} cells checked, {valid:,} in A3"
            )
        elif not self.quiet and wave % 50 == 0:
            print(f"aspect: wavefront {wave}, {evaluated} checked, {valid} valid", file=sys.stderr)

    def __exit__(self, *exc: object) -> None:
        if self._progress is not None:
            self._progress.stop()


# ----- kin ----------------------------------------------------------------------------------
def cmd_kin_ik(ctx: Context, args: argparse.Namespace) -> int:
    pose = np.radians(_finite_triple(args.pose, "--pose"))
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
        sols.append({"mode": m, "q": _deg(q), "theta2c": _deg(float(kin.theta2c(q[None], r)[0])), "eta": round(eta, 6)})
    ok = bool(sols)
    payload: dict[str, Any] = {"ok": ok, "solutions": sols}
    if not ok:
        payload["error"] = {
            "code": "NO_SOLUTION",
            "message": "no inverse-kinematics solution for this pose in the requested mode(s)",
        }
    lines = [f"m{s['mode']}: Q = {s['q']} deg, theta2C = {s['theta2c']} deg, eta = {s['eta']}" for s in sols]
    _emit(args, payload, "\n".join(lines) or payload["error"]["message"])
    return EXIT_OK if ok else EXIT_FAILED


def cmd_kin_fk(ctx: Context, args: argparse.Namespace) -> int:
    q = np.radians(_finite_triple(args.q, "--q"))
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
            raise CliError("NO_SOLUTION", f"no assembly of the platform in mode m{mode} for these joint values", EXIT_FAILED)
        r = sol.rotation
    pose = kin.pose(r[None])[0]
    payload = {
        "ok": True,
        "pose": _deg(pose),
        "pose_relative": _deg(kin.relative_pose(pose)),
        "mode": int(kin.modes(q[None], r[None])[0]),
        "eta": round(float(kin.eta(q[None], r[None])[0]), 6),
        "theta2c": _deg(float(kin.theta2c(q[None], r[None])[0])),
    }
    _emit(
        args,
        payload,
        f"P = {payload['pose']} deg (P_r = {payload['pose_relative']}), mode m{payload['mode']}, eta = {payload['eta']}",
    )
    return EXIT_OK


def cmd_kin_jac(ctx: Context, args: argparse.Namespace) -> int:
    q = np.radians(_finite_triple(args.q, "--q"))
    sol = ctx.kin.fk_mode(q, ctx.geometry.operating_mode)
    if sol is None:
        raise CliError("NO_SOLUTION", f"no assembly in the operating mode m{ctx.geometry.operating_mode}", EXIT_FAILED)
    j = ctx.kin.jacobian(q[None], sol.rotation[None])[0]
    payload = {"ok": True, "J": np.round(j, 9).tolist(), "eta": round(sol.eta, 6), "mode": sol.mode}
    _emit(args, payload, "J =\n" + "\n".join("  " + " ".join(f"{x:+.6f}" for x in row) for row in j) + f"\neta = {sol.eta:.6f}")
    return EXIT_OK


# ----- check ---------------------------------------------------------------------------------
def _check_one(ctx: Context, q_deg: Sequence[float]) -> dict:
    q = np.radians(_finite_triple(q_deg, "q"))
    aspect = ctx.aspect()
    seed, found = aspect.seeds(q[None])
    rep = ctx.checker.check(q, seed=seed[0] if found[0] else None)
    in_aspect = bool(rep.valid and aspect.contains(q[None])[0])
    return {
        "ok": True,
        "q": _deg(q),
        "valid": rep.valid,
        "in_aspect": in_aspect,
        "reasons": rep.reasons,
        "eta": round(rep.eta, 6),
        "clearance_mm": None if not math.isfinite(rep.clearance_mm) else round(rep.clearance_mm, 4),
        "closest_pair": list(rep.closest_pair) if rep.closest_pair else None,
        "mode": rep.mode,
        "pose": None if rep.pose is None else _deg(rep.pose),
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
        _emit(args, res, f"Q = {res['q']} deg: {verdict} (eta = {res['eta']}, clearance = {res['clearance_mm']} mm)")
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


# ----- aspect --------------------------------------------------------------------------------
def _aspect_summary(ctx: Context, aspect, samples: int, seed: int) -> dict:
    from planner.aspect import nonconvexity_share
    from planner.paper import TABLE1_DEG

    rng = np.random.default_rng(seed)
    pts = aspect.sample_boundary(samples, rng)
    share = nonconvexity_share(aspect, pts, ctx.geometry.q_home)
    return {
        "ok": True,
        "geometry": ctx.geometry.name,
        "geometry_sha256": ctx.geometry.sha256,
        "resolution_deg": round(float(np.degrees(aspect.resolution)), 6),
        "grid_shape": list(aspect.shape),
        "grid_cells": int(np.prod(aspect.shape)),
        "cells_in_aspect": int(len(aspect.cells)),
        "cells_evaluated": aspect.evaluated,
        "boundary_cells": int(len(aspect.boundary_cells())),
        "volume_deg3": round(aspect.volume_deg3, 1),
        "build_seconds": round(aspect.build_seconds, 3),
        "table1_in_aspect": aspect.contains(np.radians(TABLE1_DEG)).tolist(),
        "nonconvex_samples": int(len(pts)),
        "boundary_to_home_segments_leaving_share": round(share, 4),
        "cache": str(_cache_path(ctx, aspect)),
    }


def _cache_path(ctx: Context, aspect):
    from planner.aspect import cache_path

    return cache_path(ctx.geometry, aspect.resolution)


def cmd_aspect(ctx: Context, args: argparse.Namespace) -> int:
    res = None
    if getattr(args, "resolution", None) is not None:
        if not (math.isfinite(args.resolution) and 0 < args.resolution <= 10):
            raise CliError("INVALID_REQUEST", "--resolution must be in (0, 10] degrees")
        res = math.radians(args.resolution)
    if args.action == "plot":
        if not args.out:
            raise CliError("INVALID_REQUEST", "aspect plot needs --out FILE (.png; an interactive .html is written beside it)")
        aspect = ctx.aspect(resolution=res)
        from planner.plots import plot_aspect

        files = plot_aspect(aspect, ctx.geometry, args.out)
        _emit(args, {"ok": True, "files": [str(f) for f in files]}, "wrote " + ", ".join(str(f) for f in files))
        return EXIT_OK
    aspect = ctx.aspect(rebuild=args.action == "build" and args.rebuild, resolution=res)
    summary = _aspect_summary(ctx, aspect, args.samples, args.seed)
    summary["built_now"] = bool(getattr(ctx, "aspect_built", False))
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(summary, fh, indent=2)
    text = "\n".join(f"{k}: {v}" for k, v in summary.items() if k != "ok")
    _emit(args, summary, text)
    return EXIT_OK


# ----- plan and bench ----------------------------------------------------------------------
def _planner(ctx: Context):
    from planner.api import Planner

    return Planner(ctx.checker, ctx.aspect())


def cmd_plan(ctx: Context, args: argparse.Namespace) -> int:
    from planner.api import PlanRequest

    if args.remote:
        return cmd_plan_remote(ctx, args)
    q0 = np.radians(_finite_triple(args.from_q, "--from"))
    qf = None if args.to is None else np.radians(_finite_triple(args.to, "--to"))
    res = _planner(ctx).plan(PlanRequest(q0, qf, planner=args.planner, metric=args.metric, timeout=args.timeout, seed=args.seed))
    out = res.as_dict()
    if res.ok:
        text = (
            f"{res.morphology} path, {out['length_deg']} deg long, {len(res.waypoints)} waypoints "
            f"(search {out['plan_ms']['search']} ms, certify {out['plan_ms']['certify']} ms):\n"
            + "\n".join(f"  {w}" for w in out["waypoints"])
        )
    else:
        text = f"qspm: error [{out['error']['code']}]: {out['error']['message']}"
    _emit(args, out, text)
    if not res.ok:
        return (
            EXIT_BAD_INPUT
            if res.error.code in ("INVALID_REQUEST", "START_OUTSIDE_ASPECT", "GOAL_OUTSIDE_ASPECT")
            else EXIT_FAILED
        )
    return EXIT_OK


def cmd_bench(ctx: Context, args: argparse.Namespace) -> int:
    from pathlib import Path

    from planner import bench

    if args.experiment in ("ex3", "latency"):
        from services import bench as live

        if args.experiment == "ex3":
            out = live.ex3(port=args.port, out=Path(args.out) if args.out else None)
            rows = [
                f"trial {r['trial']} {r['strategy']:12s} settling {r.get('settling_s')} s, residual {r.get('residual_deg')} deg"
                for r in out["rows"]
            ]
            text = "\n".join(rows + [f"summary {out['summary']}", f"paper avg {out['paper_avg']}"])
        else:
            out = live.latency(port=args.port, n=args.n if args.n != 50 else 200)
            text = json.dumps(out)
        _emit(args, out, text)
        return EXIT_OK if out.get("ok") else EXIT_FAILED

    if args.n < 2:
        raise CliError("INVALID_REQUEST", "--n must be at least 2")
    planner = _planner(ctx)
    with _BenchProgress(ctx.quiet) as prog:
        report = bench.run(
            planner,
            args.experiment,
            args.n,
            seed=args.seed,
            timeout=args.timeout,
            progress=prog.update,
            with_reference=not args.no_reference,
        )
    files = bench.write_outputs(report, Path(args.out)) if args.out else []
    public = {k: v for k, v in report.items() if not k.startswith("_")}
    public["files"] = [str(f) for f in files]
    public["ok"] = True
    _emit(args, public, _bench_table(public))
    return EXIT_OK


def _bench_table(rep: dict) -> str:
    """Human summary: one row per morphology, ours next to the paper's Table 2 and RRT-Connect."""
    ours = rep["ours"]
    lines = [f"{rep['experiment']}: {ours['queries']} queries, success {ours['success_rate']:.1%}, share {ours['share']}"]
    lines.append(f"{'morphology':<14}{'n':>6}{'p50 ms':>10}{'p99 ms':>10}{'mean ms':>10}{'paper mean':>12}")
    paper = rep["paper_table2_ms"]
    for name, row in rep["ours"]["by_morphology"].items():
        t = row["wall_ms"]
        if t["n"]:
            ref = paper.get(name, ("", ""))[0]
            lines.append(f"{name:<14}{t['n']:>6}{t['p50']:>10.3f}{t['p99']:>10.3f}{t['mean']:>10.3f}{ref!s:>12}")
    rr = rep["rrtconnect"]["by_morphology"]["general"]["wall_ms"]
    lines.append(f"RRT-Connect alone: p50 {rr.get('p50')} ms, p99 {rr.get('p99')} ms")
    speed, length = rep["rrt_over_ours_time_ratio"].get("p50"), rep["ours_over_rrt_length_ratio"].get("p50")
    lines.append(f"RRT time / ours: p50 {speed}; ours length / RRT: p50 {length}")
    if "reference" in rep:
        r = rep["reference"]["ours_over_reference_length"]
        lines.append(f"ours length / reference: p50 {r.get('p50')}, p95 {r.get('p95')}")
    return "\n".join(lines)


class _BenchProgress:
    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet or not sys.stderr.isatty()
        self._p = None

    def __enter__(self) -> _BenchProgress:
        if not self.quiet:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

            self._p = Progress(
                BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=Console(stderr=True), transient=True
            )
            self._p.start()
            self._t = self._p.add_task("queries", total=None)
        return self

    def update(self, done: int, total: int) -> None:
        if self._p is not None:
            self._p.update(self._t, completed=done, total=total)

    def __exit__(self, *exc: object) -> None:
        if self._p is not None:
            self._p.stop()


# ----- simulated device and drivers ---------------------------------------------------------
def _device(args: argparse.Namespace):
    from drivers.config import ConfigError, load_device

    try:
        return load_device(getattr(args, "device", None) or os.environ.get("QSPM_DEVICE"))
    except ConfigError as exc:
        raise CliError("CONFIG_ERROR", str(exc)) from None


def cmd_sim(ctx: Context, args: argparse.Namespace) -> int:
    from pathlib import Path

    from drivers.sim.server import run_sim

    start = np.radians(_finite_triple(args.start, "--start")) if args.start else ctx.geometry.q_home
    g = ctx.geometry
    if np.any(start < g.joint_lower) or np.any(start > g.joint_upper):
        raise CliError("INVALID_REQUEST", "--start is outside the joint box")
    if not (math.isfinite(args.backlash) and 0 <= args.backlash <= 5):
        raise CliError("INVALID_REQUEST", "--backlash must be in [0, 5] degrees")
    device = _device(args)
    ports_file = Path(args.ports)

    def announce(ports) -> None:
        info = {
            "ok": True,
            "encoder": ports.encoder,
            "modbus": ports.modbus,
            "ports_file": str(ports_file),
            "start_deg": _deg(start),
        }
        if args.json:
            print(json.dumps(info), flush=True)
        else:
            print(f"qspm sim: encoders on {ports.encoder}, Modbus RTU on {ports.modbus} (ports in {ports_file}); Ctrl-C stops",
                  flush=True)  # fmt: skip

    run_sim(g, device, start, ports_file, args.backlash, announce)
    return EXIT_OK


def cmd_drivers_probe(ctx: Context, args: argparse.Namespace) -> int:
    from drivers.probe import probe

    try:
        with open(args.ports) as fh:
            ports = json.load(fh)
        if not isinstance(ports, dict) or not isinstance(ports.get("encoder"), str) or not isinstance(ports.get("modbus"), str):
            raise ValueError('expected {"encoder": path, "modbus": path}')
    except (OSError, ValueError) as exc:
        raise CliError("INVALID_REQUEST", f"cannot read the ports file {args.ports}: {exc}") from None
    if args.joint not in (0, 1, 2) or not (math.isfinite(args.deg) and 0 < abs(args.deg) <= 10):
        raise CliError("INVALID_REQUEST", "--joint must be 0, 1 or 2 and --deg in (0, 10]")
    out = probe(ports, _device(args), ctx.geometry, seconds=args.seconds, joint=args.joint, move_deg=args.deg)
    if out.get("ok"):
        mv = out["move"]
        rtt = out["modbus_rtt_ms"]
        text = (
            f"encoders {out['encoder_hz']} Hz, {out['bad_frames']} bad frames; "
            f"Modbus RTT p50 {rtt['p50']} ms, p99 {rtt['p99']} ms; "
            f"move {mv['deg']} deg: predicted {mv['predicted_s']} s, measured {mv['measured_s']} s, "
            f"final error {mv['final_error_deg']} deg"
        )
    else:
        text = f"qspm: probe failed: {out.get('error', out)}"
    _emit(args, out, text)
    return EXIT_OK if out.get("ok") else EXIT_FAILED


# ----- the stack and its clients -------------------------------------------------------------
def _client_session(args: argparse.Namespace):
    import zenoh

    from services.common import load_config, zenoh_config

    cfg = load_config(getattr(args, "config", None))
    if getattr(args, "connect", None):
        from dataclasses import replace

        cfg = replace(cfg, connect=(args.connect,))
    return cfg, zenoh.open(zenoh_config(cfg))


def cmd_up(ctx: Context, args: argparse.Namespace) -> int:
    from pathlib import Path

    from services.stack import up

    start = list(_finite_triple(args.start, "--start")) if args.start else None
    return up(start, port=args.port, config=args.config, record=Path(args.record) if args.record else None, device=args.device)


def reset_once(session, keys, target, strategy: str, timeout: float) -> dict:
    """Put a reset request and follow its status to the end."""
    import threading
    import uuid

    from schemas.messages import MSGPACK, ResetRequest, ResetStatus, SchemaError, decode, encode, mime_of

    rid = uuid.uuid4().hex[:12]
    phases: list[str] = []
    final: dict = {}
    done = threading.Event()

    def on_status(sample) -> None:
        try:
            st = decode(sample.payload.to_bytes(), ResetStatus, mime_of(sample.encoding))
        except SchemaError:
            return
        if st.request_id != rid:
            return
        phases.append(st.phase)
        final["status"] = st
        if st.phase in ("done", "failed", "aborted"):
            done.set()

    sub = session.declare_subscriber(keys.reset_status, on_status)
    try:
        time.sleep(0.2)  # let the subscription reach the router before the request
        t0 = time.monotonic()
        session.put(keys.reset, encode(ResetRequest(request_id=rid, target=target, strategy=strategy)), encoding=MSGPACK)
        done.wait(timeout)
        wall = time.monotonic() - t0
    finally:
        sub.undeclare()
    st = final.get("status")
    if st is None or st.phase not in ("done", "failed", "aborted"):
        return {
            "ok": False,
            "request_id": rid,
            "phases": phases,
            "error": {"code": "TIMEOUT", "message": f"no outcome in {timeout} s"},
        }
    out = {
        "ok": st.phase == "done",
        "request_id": rid,
        "phases": phases,
        "strategy": st.strategy or strategy,
        "morphology": st.morphology,
        "duration_s": None if st.duration_s is None else round(st.duration_s, 3),
        "wall_s": round(wall, 3),
        "final_error_deg": None if st.final_error is None else np.round(np.degrees(st.final_error), 4).tolist(),
        "tube_deviation_deg": None if st.tube_deviation is None else round(math.degrees(st.tube_deviation), 4),
        "path_deg": None if st.path is None else np.round(np.degrees(st.path), 4).tolist(),
    }
    if st.error is not None:
        out["error"] = {"code": st.error.code, "message": st.error.message}
    return out


def cmd_reset(ctx: Context, args: argparse.Namespace) -> int:
    from services.common import Keys

    target = None if args.to is None else np.radians(_finite_triple(args.to, "--to")).tolist()
    cfg, session = _client_session(args)
    try:
        out = reset_once(session, Keys(cfg.dev), target, args.strategy, args.timeout)
    finally:
        session.close()
    if out["ok"]:
        text = (f"reset {out['request_id']}: {' -> '.join(out['phases'])}; {out['morphology']} path, {out['strategy']}, "
                f"{out['duration_s']} s, final error {out['final_error_deg']} deg")  # fmt: skip
    else:
        text = f"reset {out['request_id']} {out['phases'][-1] if out['phases'] else 'no answer'}: {out.get('error')}"
    _emit(args, out, text)
    return EXIT_OK if out["ok"] else EXIT_FAILED


def cmd_status(ctx: Context, args: argparse.Namespace) -> int:
    import threading

    from schemas.messages import EncodersMeasuredJs, OperatingState, SchemaError, decode, mime_of
    from services.common import Keys

    cfg, session = _client_session(args)
    keys = Keys(cfg.dev)
    seen: dict = {}
    lock = threading.Lock()

    def grab(kind, name):
        def cb(sample):
            try:
                msg = decode(sample.payload.to_bytes(), kind, mime_of(sample.encoding))
            except SchemaError:
                return
            with lock:
                seen[name] = msg

        return cb

    try:
        subs = [session.declare_subscriber(keys.operating_state, grab(OperatingState, "motors")),
                session.declare_subscriber(keys.encoders_js, grab(EncodersMeasuredJs, "encoders"))]  # fmt: skip
        alive = sorted(
            str(r.ok.key_expr).rsplit("/", 1)[-1] for r in session.liveliness().get(keys.alive("*"), timeout=1.0) if r.ok
        )
        time.sleep(0.6)
        for sub in subs:
            sub.undeclare()
    finally:
        session.close()
    mot, enc = seen.get("motors"), seen.get("encoders")
    out = {
        "ok": bool(alive),
        "device": cfg.dev,
        "services": alive,
        "motors": None
        if mot is None
        else {
            "state": mot.state,
            "control": mot.control,
            "is_busy": mot.is_busy,
            "last_error": None if mot.last_error is None else mot.last_error.code,
        },  # fmt: skip
        "q_deg": None if enc is None else np.round(np.degrees(enc.q), 3).tolist(),
    }
    _emit(args, out, "\n".join(f"{k}: {v}" for k, v in out.items() if k != "ok"))
    return EXIT_OK if alive else EXIT_FAILED


def cmd_plan_remote(ctx: Context, args: argparse.Namespace) -> int:
    from schemas.messages import MSGPACK, ErrorReply, PlanReply, PlanRequestMsg, SchemaError, decode, encode, mime_of
    from services.common import Keys

    q0 = np.radians(_finite_triple(args.from_q, "--from")).tolist()
    qf = None if args.to is None else np.radians(_finite_triple(args.to, "--to")).tolist()
    if args.planner not in ("auto", "direct", "heuristic", "rrtconnect", "geodesic") or args.metric not in ("length", "time"):
        raise CliError("INVALID_REQUEST", "unknown planner or metric")
    req = PlanRequestMsg(q0=q0, qf=qf, planner=args.planner, metric=args.metric, timeout=args.timeout)
    cfg, session = _client_session(args)
    try:
        t0 = time.perf_counter()
        replies = list(session.get(Keys(cfg.dev).plan, payload=encode(req), encoding=MSGPACK, timeout=args.timeout + 2))
        rtt = (time.perf_counter() - t0) * 1e3
    finally:
        session.close()
    ok = [r.ok for r in replies if r.ok is not None]
    if not ok:
        raise CliError("NO_PLANNER", "no planner service answered (is `qspm up` running?)", EXIT_FAILED)
    data, mime = ok[0].payload.to_bytes(), mime_of(ok[0].encoding)
    try:
        rep = decode(data, PlanReply, mime)
    except SchemaError:
        err = decode(data, ErrorReply, mime)
        raise CliError(err.error.code, err.error.message, EXIT_FAILED) from None
    out = {"ok": True, "waypoints": np.round(np.degrees(rep.waypoints), 6).tolist(), "morphology": rep.morphology,
           "length_deg": round(math.degrees(rep.length), 4), "plan_ms": {"search": rep.search_ms, "certify": rep.certify_ms,
           "total": rep.wall_ms}, "rtt_ms": round(rtt, 3), "remote": True}  # fmt: skip
    _emit(args, out, f"{rep.morphology} path, {out['length_deg']} deg, rtt {out['rtt_ms']} ms: {out['waypoints']}")
    return EXIT_OK


def cmd_record(ctx: Context, args: argparse.Namespace) -> int:
    from pathlib import Path

    from services.recorder import plot, to_csv

    try:
        if args.action == "plot":
            files = [plot(Path(args.file), Path(args.out) if args.out.endswith(".png") else Path(args.out) / "recording.png")]
        else:
            files = to_csv(Path(args.file), Path(args.out))
    except (OSError, ValueError) as exc:
        raise CliError("INVALID_REQUEST", f"cannot convert {args.file}: {exc}") from None
    _emit(args, {"ok": True, "files": [str(f) for f in files]}, "wrote " + ", ".join(str(f) for f in files))
    return EXIT_OK


# ----- parser --------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="qspm", description="Control software of the Quasi-Spherical Parallel Manipulator (angles in degrees).")
    p.add_argument("--geometry", metavar="FILE", help="geometry TOML (default: the built-in stand-in; env QSPM_GEOMETRY)")
    p.add_argument("--quiet", action="store_true", help="no progress output on stderr")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    def add_json(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--json", action="store_true", help="machine-readable JSON on stdout")

    kin = sub.add_parser("kin", help="kinematics: ik, fk, jac")
    ksub = kin.add_subparsers(dest="kin_command", required=True, parser_class=_Parser)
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

    asp = sub.add_parser("aspect", help="the aspect A3: build, info, plot")
    asp.add_argument("action", choices=("build", "info", "plot"))
    asp.add_argument("--out", metavar="FILE", help="plot: PNG path (HTML beside it); build/info: also write the JSON here")
    asp.add_argument("--resolution", type=float, metavar="DEG", help="grid cell size (default from the geometry file)")
    asp.add_argument("--rebuild", action="store_true", help="build: ignore the cache")
    asp.add_argument("--samples", type=int, default=2000, help="boundary samples for the non-convexity share")
    asp.add_argument("--seed", type=int, default=0)
    add_json(asp)
    asp.set_defaults(func=cmd_aspect)
    pl = sub.add_parser("plan", help="plan a certified joint path inside A3 (goal defaults to Q_C)")
    pl.add_argument("--from", dest="from_q", nargs=3, type=float, required=True, metavar=("A", "B", "C"))
    pl.add_argument("--to", nargs=3, type=float, metavar=("A", "B", "C"))
    pl.add_argument("--planner", default="auto", help="auto | direct | heuristic | rrtconnect | geodesic")
    pl.add_argument("--metric", default="length", help="length | time")
    pl.add_argument("--timeout", type=float, default=1.0, help="seconds (default 1)")
    pl.add_argument("--seed", type=int, help="RRT-Connect random seed")
    pl.add_argument("--remote", action="store_true", help="ask the planner service over Zenoh")
    pl.add_argument("--connect", help="Zenoh router endpoint (default from the stack config)")
    pl.add_argument("--config", help="stack TOML")
    add_json(pl)
    pl.set_defaults(func=cmd_plan)

    bn = sub.add_parser("bench", help="benchmarks: ex1, ex2 (planner); ex3, latency (the running stack)")
    bn.add_argument("experiment", choices=("ex1", "ex2", "ex3", "latency"))
    bn.add_argument("--port", type=int, default=17470, help="ex3/latency: router port of the stack they start")
    bn.add_argument("--n", type=int, default=50, help="boundary points (ex2: n*(n-1) pairs)")
    bn.add_argument("--seed", type=int, default=0)
    bn.add_argument("--timeout", type=float, default=1.0, help="per-query timeout, seconds")
    bn.add_argument("--out", metavar="DIR", help="write bench-<exp>.json and a Fig. 9-like PNG here")
    bn.add_argument("--no-reference", action="store_true", help="skip the near-optimal reference paths")
    add_json(bn)
    bn.set_defaults(func=cmd_bench)
    sim = sub.add_parser("sim", help="run the simulated device (digital twin) on two pseudo-terminals")
    sim.add_argument("--start", nargs=3, type=float, metavar=("A", "B", "C"), help="start joint values (default Q_C)")
    sim.add_argument("--ports", default="qspm-sim-ports.json", help="write the port paths here (JSON)")
    sim.add_argument("--device", metavar="FILE", help="device config TOML (default: the simulated device; env QSPM_DEVICE)")
    sim.add_argument("--backlash", type=float, default=0.0, metavar="DEG", help="joint backlash to simulate")
    add_json(sim)
    sim.set_defaults(func=cmd_sim)

    upp = sub.add_parser("up", help="router + simulated device + all services on 127.0.0.1 until Ctrl-C")
    upp.add_argument("--start", nargs=3, type=float, metavar=("A", "B", "C"), help="simulated start pose (default Q_C)")
    upp.add_argument("--port", type=int, default=7447, help="router TCP port on 127.0.0.1")
    upp.add_argument("--config", help="stack TOML")
    upp.add_argument("--device", metavar="FILE", help="device config TOML for the simulated device")
    upp.add_argument("--record", metavar="FILE", help="MCAP file for the recorder")
    upp.set_defaults(func=cmd_up, json=False)

    rs = sub.add_parser("reset", help="reset the device (to Q_C, or --to a point of A3) and wait for the outcome")
    rs.add_argument("--to", nargs=3, type=float, metavar=("A", "B", "C"))
    rs.add_argument("--strategy", choices=("paper", "synchronized"), default="paper")
    rs.add_argument("--timeout", type=float, default=120.0)
    rs.add_argument("--connect", help="Zenoh router endpoint")
    rs.add_argument("--config", help="stack TOML")
    add_json(rs)
    rs.set_defaults(func=cmd_reset)

    stp = sub.add_parser("status", help="which services are alive, motor state, measured joints")
    stp.add_argument("--connect", help="Zenoh router endpoint")
    stp.add_argument("--config", help="stack TOML")
    add_json(stp)
    stp.set_defaults(func=cmd_status)

    rec = sub.add_parser("record", help="recordings: csv FILE --out DIR, plot FILE --out PNG")
    rec.add_argument("action", choices=("csv", "plot"))
    rec.add_argument("file")
    rec.add_argument("--out", default="qspm-csv")
    add_json(rec)
    rec.set_defaults(func=cmd_record)

    drv = sub.add_parser("drivers", help="hardware drivers: probe")
    dsub = drv.add_subparsers(dest="drivers_command", required=True, parser_class=_Parser)
    pr = dsub.add_parser("probe", help="read encoders, time Modbus, move one joint and back")
    pr.add_argument("--ports", default="qspm-sim-ports.json", help="JSON with the encoder and Modbus port paths")
    pr.add_argument("--device", metavar="FILE", help="device config TOML")
    pr.add_argument("--seconds", type=float, default=2.0, help="how long to read the encoders")
    pr.add_argument("--joint", type=int, default=0, help="joint to move (0, 1, 2)")
    pr.add_argument("--deg", type=float, default=3.0, help="how far to move it")
    add_json(pr)
    pr.set_defaults(func=cmd_drivers_probe)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    want_json = "--json" in argv
    try:
        args = build_parser().parse_args(argv)
        if not hasattr(args, "json"):
            args.json = want_json
        ctx = Context(args.geometry or os.environ.get("QSPM_GEOMETRY"), args.quiet)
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


if __name__ == "__main__":
    sys.exit(main())
