"""Benchmarks Ex1 and Ex2 (paper 2.5, Table 2): our planner and OMPL RRT-Connect, same queries.

Numbers go to JSON (medians and percentiles next to the paper's mean/std); nothing here
asserts a time.
"""

from __future__ import annotations

import json
import math
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np

from planner.api import Planner, PlanRequest, PlanResult
from planner.paper import TABLE2_MS
from planner.polyline import path_lengths
from qspm.bench.reference import GeodesicReference
from qspm.bench.stats import percentiles
from schemas.names import MORPHOLOGIES


def _stats(x: list[float]) -> dict:
    if not x:
        return {"n": 0}
    a = np.asarray(x, dtype=float)
    return {"mean": round(float(a.mean()), 4), "std": round(float(a.std()), 4), **percentiles(x, 4)}


def queries(planner: Planner, experiment: str, n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    pts = planner.aspect.sample_boundary(n, rng, checker=planner.checker)
    if experiment == "ex1":
        return [(p, planner.home) for p in pts]
    return [(a, b) for i, a in enumerate(pts) for j, b in enumerate(pts) if i != j]


def summarise(results: list[PlanResult]) -> dict:
    groups: dict[str, list[PlanResult]] = {m: [] for m in MORPHOLOGIES}
    for r in results:
        if r.ok:
            groups[r.morphology].append(r)
    ok = [r for r in results if r.ok]
    out: dict = {
        "queries": len(results),
        "success_rate": round(len(ok) / max(1, len(results)), 4),
        "failures": {},
        "share": {k: round(len(v) / max(1, len(results)), 4) for k, v in groups.items()},
    }
    for r in results:
        if not r.ok:
            out["failures"][r.error.code] = out["failures"].get(r.error.code, 0) + 1
    rows = {
        **groups,
        "cis_or_trans": groups["cis"] + groups["trans"],
        "direct_or_heuristic": groups["direct"] + groups["cis"] + groups["trans"],  # the paper's planner
        "general": ok,
    }
    out["by_morphology"] = {
        name: {
            "wall_ms": _stats([r.wall_ms for r in rs]),
            "search_ms": _stats([r.search_ms for r in rs]),
            "certify_ms": _stats([r.certify_ms for r in rs]),
            "length_deg": _stats([math.degrees(r.length_l2) for r in rs]),
        }
        for name, rs in rows.items()
    }
    return out


def reference_lengths(
    planner: Planner, qs: list[tuple[np.ndarray, np.ndarray]], progress=None
) -> tuple[list[float], int]:
    """Certified near-optimal reference length per query (NaN where none certified)."""
    ref = GeodesicReference(planner.aspect, planner.screen, factor=2)
    trees: dict[bytes, tuple] = {}
    out, certified = [], 0
    for a, b in qs:
        key = b.tobytes()  # one Dijkstra tree per distinct goal
        if key not in trees:
            trees[key] = ref.tree(b)
        raw = ref.path(trees[key], b, a)
        if raw is None:
            out.append(math.nan)
            continue
        raw = raw[::-1]
        best = math.nan
        # The shortened path first; if the exact check refuses it (the grid is not exact at
        # dA3), the raw grid path, which hugs cell centres.
        for wp in (ref.shorten(raw), raw):
            if planner.certifier.certify(wp).ok:
                best = path_lengths(wp)[0]
                break
        certified += math.isfinite(best)
        out.append(best)
    return out, certified


def time_report(planner: Planner, qs: list[tuple[np.ndarray, np.ndarray]], results: list[PlanResult]) -> dict:
    """Motion time against the grid's least-time bound: the L-inf travel of each path over
    the time field's travel from its start to its goal (one field per distinct goal)."""
    from planner.planners.timefield import TimeField

    fields: dict[bytes, TimeField] = {}
    ratios = []
    for (a, b), res in zip(qs, results):
        if not res.ok:
            continue
        key = b.tobytes()
        if key not in fields:
            if np.allclose(b, planner.home):  # the plain 26-connected bound, cached
                fields[key] = TimeField.load_or_build(planner.aspect, planner.checker.geometry, b, corners=False)
            else:
                fields[key] = TimeField(planner.aspect, b, corners=False)
        bound = fields[key].bound_rad(a)
        if bound:
            ratios.append(res.length_linf_sum / bound)
    return {
        "motion_over_bound": {**_stats(ratios), "max": round(max(ratios), 4) if ratios else None},
        "bound": "26-connected L-inf distance on the A3 grid (cells x resolution, corners may be cut), per goal",
        "fields_built": len(fields),
    }


def run(
    planner: Planner,
    experiment: str,
    n: int,
    seed: int = 0,
    timeout: float = 1.0,
    progress: Callable[[int, int], None] | None = None,
    with_reference: bool = True,
    metric: str = "length",
) -> dict:
    qs = queries(planner, experiment, n, seed)
    planner.warm_up()
    t0 = time.perf_counter()
    ours, exact, rrt = _plan_all(planner, qs, seed, timeout, metric, progress)
    both = [(o, r) for o, r in zip(ours, rrt) if o.ok and r.ok]
    speed = [r.wall_ms / o.wall_ms for o, r in both]
    speed_exact = [r.wall_ms / e.wall_ms for e, r in zip(exact, rrt) if e.ok and r.ok]
    search_speed = [r.search_ms / o.search_ms for o, r in both if o.search_ms > 0]
    length = [o.length_l2 / r.length_l2 for o, r in both]
    certs = [o.certificate for o in ours if o.ok and o.certificate is not None]
    report = {
        "experiment": experiment,
        "n_points": n,
        "seed": seed,
        "timeout_s": timeout,
        "wall_s": round(time.perf_counter() - t0, 3),
        "ours": summarise(ours),
        "ours_exact_certifier": summarise(exact),  # the previous figures, same queries, same run
        "rrtconnect": summarise(rrt),
        "rrt_over_ours_time_ratio": _stats(speed),  # whole requests (both include certification)
        "rrt_over_ours_exact_certifier_time_ratio": _stats(speed_exact),
        "certified_cells": {
            "by_cells": _stats([c.by_cells for c in certs]),  # share of each path's length
            "paths_without_exact_part": round(sum(c.exact_parts == 0 for c in certs) / max(1, len(certs)), 4),
            "exact_parts": _stats([c.exact_parts for c in certs]),
        },
        "rrt_over_ours_search_ratio": _stats(search_speed),  # search alone
        "ours_over_rrt_length_ratio": _stats(length),
        "metric": metric,
        "paper_table2_ms": TABLE2_MS[experiment],
        "_paths": [np.degrees(o.waypoints).tolist() for o in ours if o.ok],
    }
    if metric == "time":
        report["time"] = time_report(planner, qs, ours)
    if with_reference:
        ref_len, ref_ok = reference_lengths(planner, qs)
        ratio = [o.length_l2 / rl for o, rl in zip(ours, ref_len) if o.ok and math.isfinite(rl)]
        report["reference"] = {
            "method": "26-connected Dijkstra on A3 coarsened 2x (conservative), any-angle shortening, certified",
            "certified": ref_ok,
            "ours_over_reference_length": {
                **_stats(ratio),
                "p95": round(float(np.percentile(ratio, 95)), 4) if ratio else None,
            },
        }
    return report


def _plan_all(planner: Planner, qs, seed: int, timeout: float, metric: str, progress) -> tuple[list, list, list]:
    """Every query by our planner with the certified cells, with the exact certifier only,
    and by RRT-Connect."""
    ours: list[PlanResult] = []
    exact: list[PlanResult] = []  # the same planner with the exact certifier only (before certified cells)
    rrt: list[PlanResult] = []
    for k, (a, b) in enumerate(qs):
        # The two variants take turns going first: the second run of a query finds its grid
        # cells and code in the CPU caches, so neither variant always gets the warm caches.
        for cells in (True, False) if k % 2 == 0 else (False, True):
            planner.certifier.use_cells = cells
            try:
                res = planner.plan(PlanRequest(a, b, timeout=timeout, seed=seed + k, metric=metric))
            finally:
                planner.certifier.use_cells = True
            (ours if cells else exact).append(res)
        rrt.append(planner.plan(PlanRequest(a, b, planner="rrtconnect", timeout=timeout, seed=seed + k)))
        if progress:
            progress(k + 1, len(qs))
    return ours, exact, rrt


def write_outputs(report: dict, out_dir: Path) -> list[Path]:
    """JSON report plus a figure like the paper's Fig. 9 (non-direct paths in joint space)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    name = report["experiment"]
    js = out_dir / f"bench-{name}.json"
    js.write_text(json.dumps({k: v for k, v in report.items() if not k.startswith("_")}, indent=2))
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    paths = [np.array(p) for p in report["_paths"] if len(p) > 2][:20]
    for p in paths:
        ax.plot(p[:, 0], p[:, 1], p[:, 2], "-.", lw=1)
        ax.scatter(*p[0], s=8, c="k")
    ax.set_xlabel(r"$\theta_{1A}$ [°]")
    ax.set_ylabel(r"$\theta_{1B}$ [°]")
    ax.set_zlabel(r"$\theta_{1C}$ [°]")
    ax.set_title(f"{name}: {len(paths)} non-direct certified paths")
    png = out_dir / f"bench-{name}-paths.png"
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return [js, png]


def machine_info() -> dict:
    """What a number was measured on: cores, Python and the versions of what does the work
    (benchmarks on a shared 2-core machine are only comparable with this beside them)."""
    import os
    import platform
    from importlib import metadata

    def version(dist: str) -> str | None:
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            return None

    return {
        "cores": os.cpu_count(),
        "cores_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "machine": platform.machine(),
        "python": platform.python_version(),
        "versions": {d: version(d) for d in ("numba", "numpy", "ompl", "eclipse-zenoh", "python-fcl", "pymodbus")},
    }


def aspect_build(checker, resolutions_deg: tuple[float, ...] = (1.0, 0.5), repeat: int = 3, progress=None) -> dict:
    """Aspect build time (fresh, not from the cache), memory and size on disk per resolution.
    The first build of the run also compiles the kernels if numba's cache is cold: its time
    is reported apart, and the percentiles are over the builds after it."""
    import resource
    import tempfile

    from planner.aspect import build_aspect

    rows = []
    for res_deg in resolutions_deg:
        times, first = [], None
        for k in range(repeat + (1 if not rows else 0)):
            aspect = build_aspect(checker, math.radians(res_deg))
            if not rows and k == 0:
                first = aspect.build_seconds
                continue
            times.append(aspect.build_seconds)
            if progress:
                progress(len(times), repeat)
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "aspect.npz"
            aspect.save(path)
            disk = path.stat().st_size
        arrays = [
            aspect.mask,
            aspect.cells,
            aspect.quats,
            aspect.clear_lb,
            aspect.eta_lb,
            aspect.certified,
            aspect.certified_flat,
        ]
        rows.append(
            {
                "resolution_deg": res_deg,
                "build_s": _stats(times),
                "first_build_s": None if first is None else round(first, 3),
                "cells_in_aspect": int(len(aspect.cells)),
                "cells_evaluated": int(aspect.evaluated),
                "certified_share": round(float(aspect.certified.mean()), 4),
                "memory_mb": round(sum(a.nbytes for a in arrays) / 2**20, 1),
                "disk_mb": round(disk / 2**20, 1),
                "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
            }
        )
    return {"experiment": "aspect", "repeat": repeat, "rows": rows, "target_s_at_1deg": 5.0}


def tube_cost(
    line: Planner,
    tube: Planner,
    n: int,
    seed: int = 0,
    timeout: float = 1.0,
    metric: str = "time",
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    """What planning in the execution tube costs, on the Ex1 and Ex2 query sets, both planners
    on the same queries in one run (taking turns to go first): the share of answers certified
    in their tube, and, over the queries both answer with the tube planner's path in its tube,
    the ratios of its L-inf length (motion time at the joint speed limit, ramps aside) and L2
    length to the path-only planner's, and both planners' wall times."""
    line.warm_up()
    tube.warm_up()
    out: dict = {
        "metric": metric,
        "seed": seed,
        "timeout_s": timeout,
        "tube_radius_deg": round(math.degrees(tube.tube.radius), 4),
    }
    sets = {"ex1": queries(line, "ex1", n, seed), "ex2": queries(line, "ex2", max(2, int(math.sqrt(n)) + 1), seed)}
    total = sum(len(q) for q in sets.values())
    done = 0
    for name, qs in sets.items():
        a_res: list[PlanResult] = []
        b_res: list[PlanResult] = []
        for k, (a, b) in enumerate(qs):
            req = PlanRequest(a, b, timeout=timeout, seed=seed + k, metric=metric)
            order = (line, tube) if k % 2 == 0 else (tube, line)
            got = {id(p): p.plan(req) for p in order}
            a_res.append(got[id(line)])
            b_res.append(got[id(tube)])
            done += 1
            if progress:
                progress(done, total)
        in_tube = [(x, y) for x, y in zip(a_res, b_res) if x.ok and y.ok and y.certificate.tube_radius > 0]
        out[name] = {
            "queries": len(qs),
            "answered": sum(y.ok for y in b_res),
            "answered_path_only": sum(x.ok for x in a_res),
            "refused": dict(Counter(y.error.code for y in b_res if not y.ok)),
            "in_tube_share": round(len(in_tube) / max(1, sum(y.ok for y in b_res)), 4),
            "linf_ratio": _stats([y.length_linf_sum / x.length_linf_sum for x, y in in_tube if x.length_linf_sum > 0]),
            "l2_ratio": _stats([y.length_l2 / x.length_l2 for x, y in in_tube if x.length_l2 > 0]),
            "wall_ms_path_only": _stats([x.wall_ms for x in a_res if x.ok]),
            "wall_ms_tube": _stats([y.wall_ms for y in b_res if y.ok]),
        }
    return out
