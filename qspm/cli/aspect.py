"""`qspm aspect build|info|plot`: the aspect A3 grid."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np

from qspm.cli.common import EXIT_OK, CliError, Context, add_json, emit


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
            raise CliError(
                "INVALID_REQUEST", "aspect plot needs --out FILE (.png; an interactive .html is written beside it)"
            )
        aspect = ctx.aspect(resolution=res)
        from qspm.bench.plots import plot_aspect
        from qspm.cli.common import need_bench_extra

        need_bench_extra("qspm aspect plot")

        files = plot_aspect(aspect, ctx.geometry, args.out)
        emit(args, {"ok": True, "files": [str(f) for f in files]}, "wrote " + ", ".join(str(f) for f in files))
        return EXIT_OK
    aspect = ctx.aspect(rebuild=args.action == "build" and args.rebuild, resolution=res)
    summary = _aspect_summary(ctx, aspect, args.samples, args.seed)
    summary["built_now"] = bool(getattr(ctx, "aspect_built", False))
    if args.action == "build" and args.warm:
        summary["warm_seconds"] = _warm(ctx)
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(summary, fh, indent=2)
    text = "\n".join(f"{k}: {v}" for k, v in summary.items() if k != "ok")
    emit(args, summary, text)
    return EXIT_OK


def _warm(ctx: Context) -> float:
    """`qspm warm`'s steps (services/warmup.py), for `aspect build --warm`."""
    from services.warmup import warm

    return warm(ctx.checker)["seconds"]


def register(sub) -> None:
    asp = sub.add_parser("aspect", help="the aspect A3: build, info, plot")
    asp.add_argument("action", choices=("build", "info", "plot"))
    asp.add_argument(
        "--out", metavar="FILE", help="plot: PNG path (HTML beside it); build/info: also write the JSON here"
    )
    asp.add_argument("--resolution", type=float, metavar="DEG", help="grid cell size (default from the geometry file)")
    asp.add_argument("--rebuild", action="store_true", help="build: ignore the cache")
    asp.add_argument(
        "--warm",
        action="store_true",
        help="build: then what qspm warm does (the fields and every kernel the services use)",
    )
    asp.add_argument("--samples", type=int, default=2000, help="boundary samples for the non-convexity share")
    asp.add_argument("--seed", type=int, default=0)
    add_json(asp)
    asp.set_defaults(func=cmd_aspect)
