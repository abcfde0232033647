"""`qspm bench safety`: what the device did, judged state by state.

A stack of its own on the simulated device; random point-to-point resets back to back
(targets inside A3, near dA3 and outside it, both strategies and both metrics, resets to
Q_C among them), e-stops at random moments of some moves; the encoder feed recorded whole.
Every distinct measured state is then judged with the planner's exact check (assembly, mode,
W_app, eta, clearance with the margin): how many are invalid, how many outside A3 (their
cell and its neighbours not A3 cells), the smallest clearance seen, and the outcomes by code.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections import Counter

import numpy as np

from motion.model import STRATEGIES
from qspm.bench.stats import percentiles
from qspm.harness import Running, Trace, reset
from schemas.messages import Estop, encode
from services.config import load_config
from services.keys import Keys

KINDS = ("inside", "near", "outside", "home")
KIND_WEIGHTS = (0.55, 0.25, 0.1, 0.1)
ESTOP_SHARE = 0.1  # of the moves that start, e-stopped at a random moment
ESTOP_HOLDOFF_S = 1.1  # the orchestrator takes resets again 1 s after an e-stop
REACH_DEG = 25.0
# Between two requests: the router admits 200 resets a second from a session and drops the
# rest silently (docs/safety.md), which a refusal answered in 3 ms followed by the next put
# once ran into.
PAUSE_S = 0.05
RESET_TIMEOUT_S = 120.0  # inside / near targets are drawn within this box around the current state


def _targets(aspect, checker, rng: np.random.Generator, n_pool: int = 4000) -> dict[str, np.ndarray]:
    """Pools of targets: A3 cell centres (inside), boundary samples (near), states of the
    joint box whose cell and neighbours are not A3 cells (outside)."""
    inside = aspect.centre(np.stack(np.unravel_index(rng.choice(aspect.cells, n_pool), aspect.shape), axis=1))
    near = aspect.sample_boundary(n_pool // 4, rng, checker)
    lo, hi = checker.geometry.joint_lower, checker.geometry.joint_upper
    box = lo + rng.random((n_pool, 3)) * (hi - lo)
    outside = box[~aspect.touches(box)]
    return {"inside": inside, "near": near, "outside": outside}


def _pick(pool: np.ndarray, q: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A target of the pool within REACH_DEG of q on every joint (any, when none is)."""
    close = np.flatnonzero(np.all(np.abs(pool - q) <= math.radians(REACH_DEG), axis=1))
    return pool[rng.choice(close)] if len(close) else pool[rng.integers(len(pool))]


def judge(states: np.ndarray, aspect, checker) -> dict:
    """The planner's exact check on every state: counts of invalid ones (by reason) and of ones
    outside A3, the smallest clearance and where."""
    from planner.validity import reason_names

    out = {"states": len(states), "outside_a3": 0, "invalid": 0, "by_reason": {}, "min_clearance_mm": None}
    out["_bad"] = np.zeros(0, dtype=np.int64)  # indices of the states refused or outside (taken by campaign)
    if not len(states):
        return out
    seeds, found = aspect.seeds(states)
    out["outside_a3"] = int((~found).sum())
    q = states[found]
    r, assembled = checker.kin.fk_newton(q, seeds[found])
    ev = checker.evaluate(q, r, exact_clearance=True)
    reasons = np.where(assembled, ev.reasons, -1)
    bad = reasons != 0
    out["invalid"] = int(bad.sum())
    out["_bad"] = np.concatenate([np.flatnonzero(~found), np.flatnonzero(found)[bad]])
    out["by_reason"] = dict(Counter("no_assembly" if b < 0 else ",".join(reason_names(int(b))) for b in reasons[bad]))
    clear = np.where(np.isfinite(ev.clearance_mm), ev.clearance_mm, np.inf)
    k = int(np.argmin(clear))
    out["min_clearance_mm"] = round(float(clear[k]), 4)
    out["min_clearance_at_deg"] = np.round(np.degrees(q[k]), 3).tolist()
    if bad.any():
        out["invalid_examples_deg"] = np.round(np.degrees(q[bad][:5]), 3).tolist()
    return out


def campaign(resets: int = 500, seed: int = 0, port: int = 17472, progress=None) -> dict:
    """Run the campaign (module docstring) on a stack of its own and judge it."""
    with Running(port) as session:
        return campaign_on(session, Keys(load_config().dev), resets, seed, progress)


def campaign_on(session, keys: Keys, resets: int, seed: int = 0, progress=None) -> dict:
    """The campaign on a running stack reached by session (its motors enabled or not)."""
    from planner.aspect import load_or_build
    from planner.geometry import load_geometry
    from planner.validity import ValidityChecker

    rng = np.random.default_rng(seed)
    checker = ValidityChecker(load_geometry())
    aspect, _ = load_or_build(checker)
    pools = _targets(aspect, checker, rng)
    rows: list[dict] = []
    t_start = time.monotonic()
    trace = Trace(session, keys)
    try:
        for i in range(resets):
            rows.append(_one(session, keys, trace, pools, rng, i))
            if progress is not None:
                progress(i + 1, resets, rows[-1])
        time.sleep(0.5)  # the last samples
        with trace.lock:
            samples = np.array([s[1] for s in trace.samples], dtype=float).reshape(-1, 3)
            stamps = np.array([s[0] for s in trace.samples], dtype=float)
    finally:
        trace.close()
    distinct, inverse = np.unique(np.round(samples, 12), axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    judged = judge(distinct, aspect, checker)
    # each move's own share: the distinct states it passed that the check refused
    bad = np.zeros(len(distinct), dtype=bool)
    bad[judged.pop("_bad")] = True
    for row in rows:
        during = inverse[(stamps >= row.pop("_t0")) & (stamps <= row.pop("_t1"))]
        row["invalid_states"] = int(np.unique(during[bad[during]]).size)
    judged["invalid_in_tube_moves"] = sum(r["invalid_states"] for r in rows if _kind_of_move(r) == "tube")
    judged["invalid_in_start_zone_moves"] = sum(r["invalid_states"] for r in rows if _kind_of_move(r) == "start_zone")
    judged["invalid_in_curve_only_moves"] = sum(r["invalid_states"] for r in rows if _kind_of_move(r) == "curve")
    outcomes = Counter(f"{r['phase']}:{r['code']}" if r["code"] else r["phase"] for r in rows)
    moved = [r for r in rows if r["tube_radius_deg"] is not None]
    tubes = [r["tube_deviation_deg"] for r in rows if r["tube_deviation_deg"] is not None]
    report = {
        "resets": len(rows),
        "seconds": round(time.monotonic() - t_start, 1),
        "samples": len(samples),
        "judged": judged,
        "outcomes": dict(sorted(outcomes.items())),
        "by_kind": {k: dict(Counter(r["phase"] for r in rows if r["kind"] == k)) for k in KINDS},
        "estops": sum(r["estop"] for r in rows),
        "moves_in_tube": sum(1 for r in moved if _kind_of_move(r) == "tube"),
        "moves_in_tube_beyond_a_start_zone": sum(1 for r in moved if _kind_of_move(r) == "start_zone"),
        "moves_curve_only": sum(1 for r in moved if _kind_of_move(r) == "curve"),
        "tube_deviation_deg": percentiles(tubes, 4, with_max=True) if tubes else None,
        "rows": rows,
    }
    report["ok"] = judged["invalid"] == 0 and judged["outside_a3"] == 0 and "failed:INTERNAL" not in outcomes
    return report


def _one(session, keys: Keys, trace: Trace, pools, rng: np.random.Generator, i: int) -> dict:
    """One reset of the campaign: its target drawn, an e-stop perhaps scheduled, its outcome."""
    kind = str(rng.choice(KINDS, p=KIND_WEIGHTS))
    with trace.lock:
        q = np.array(trace.samples[-1][1]) if trace.samples else np.zeros(3)
    target = None if kind == "home" else _pick(pools[kind], q, rng)
    strategy = str(rng.choice(STRATEGIES))
    metric = str(rng.choice(("time", "length")))
    estop = kind != "outside" and rng.random() < ESTOP_SHARE
    timer, sent = None, []

    def estop_now() -> None:
        sent.append(time.monotonic())
        session.put(keys.estop, encode(Estop(reason=f"campaign reset {i}")))

    if estop:
        timer = threading.Timer(float(rng.uniform(0.2, 3.0)), estop_now)
        timer.start()
    time.sleep(PAUSE_S)
    t0 = time.monotonic()
    try:
        st, _, motion_s = reset(
            session,
            keys,
            target=None if target is None else target.tolist(),
            strategy=strategy,
            metric=metric,
            timeout=RESET_TIMEOUT_S,
        )
    except TimeoutError as exc:  # no outcome heard (a lost request): said, and the campaign goes on
        _cancel(timer)
        return _row(i, kind, strategy, metric, estop, t0, phase="timeout", code="TIMEOUT", message=str(exc))
    _cancel(timer)
    with trace.lock:
        radius = trace.tube_radius.get(st.request_id)  # None: no move started
        tube_from = trace.tube_from.get(st.request_id)
    if sent:  # the e-stop went out (whatever the reset's outcome): the next reset after its hold-off
        time.sleep(max(0.0, sent[0] + ESTOP_HOLDOFF_S + 0.05 - time.monotonic()))
    return _row(
        i,
        kind,
        strategy,
        metric,
        estop,
        t0,
        phase=st.phase,
        code=None if st.error is None else st.error.code,
        message=None if st.error is None else st.error.message[:200],
        motion_s=None if motion_s is None else round(motion_s, 3),
        tube_deviation_deg=None if st.tube_deviation is None else round(math.degrees(st.tube_deviation), 4),
        tube_radius_deg=None if radius is None else round(math.degrees(radius), 4),
        tube_from_deg=None if tube_from is None else round(math.degrees(tube_from), 1),
        start_deg=np.round(np.degrees(q), 3).tolist(),
        target_deg=None if target is None else np.round(np.degrees(target), 3).tolist(),
        notice=st.notice,
    )


def _cancel(timer: threading.Timer | None) -> None:
    """The e-stop not sent if not yet due; if it is being sent now, once it has been."""
    if timer is not None:
        timer.cancel()
        timer.join()


def _kind_of_move(row: dict) -> str | None:
    """How a move's curve was certified: in its tube (`tube`), in its tube beyond a zone around
    a start without room (`start_zone`), on its curve alone (`curve`); None: no move."""
    if row["tube_radius_deg"] is None:
        return None
    if row["tube_radius_deg"] == 0:
        return "curve"
    return "start_zone" if (row.get("tube_from_deg") or 0) > 0 else "tube"


def _row(i: int, kind: str, strategy: str, metric: str, estop: bool, t0: float, **outcome) -> dict:
    row = {
        "_t0": t0,
        "_t1": time.monotonic(),
        "i": i,
        "kind": kind,
        "strategy": strategy,
        "metric": metric,
        "estop": bool(estop),
        "seconds": round(time.monotonic() - t0, 3),
        "motion_s": None,
        "tube_deviation_deg": None,
        "tube_radius_deg": None,
        "tube_from_deg": None,
        "notice": None,
        "message": None,
    }
    row.update(outcome)
    return row


def print_progress(done: int, total: int, row: dict) -> None:
    print(
        f"safety: {done}/{total} {row['kind']:7s} {row['strategy']:12s} {row['phase']}"
        + (f" {row['code']}" if row["code"] else ""),
        file=sys.stderr,
        flush=True,
    )
