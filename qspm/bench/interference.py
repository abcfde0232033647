"""`qspm bench interference`: a hand pushing the simulated device's handle mid-move.

A stack of its own, its simulated device driven by a hand script (drivers/sim/hand.py,
`qspm up --hand`). Each push: a move from Q_C to a random point near it (or back), and a
push of random strength and direction some time after the motion starts; the hand then
holds the handle where it is for half a second and lets go. Measured per push, from the
simulator's own clock (its event log): the detection latency, push onset to every drive in
torque mode; the largest deviation from the predicted curve before the hand-back (the
reset's tube deviation); and whether the next reset, from wherever the hand left the
device, worked. Then resets with no push count the false aborts. Both with and without a
hand resting on the handle (a steady 5 % of the drives' torque limit on every joint).
"""

from __future__ import annotations

import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from drivers.config import load_device
from drivers.sim.hand import push_script
from planner.paper import Q_C_DEG
from qspm.bench.stats import percentiles
from qspm.harness import Running, reset
from services.config import load_config
from services.keys import Keys

REST_SHARE = 0.05  # a resting hand: this share of the drives' torque limit at the joint, on every joint
STRENGTH_NM = (0.3, 0.8)  # a push's torque on the joints (its L2 norm), N m
REACH_DEG = 8.0  # moves go to random points this far (L-inf) from Q_C and back


def interference(
    port: int = 17472, pushes: int = 50, resets: int = 100, strategy: str = "smooth", seed: int = 0, progress=None
) -> dict:
    """Pushes and push-free resets, half of each with a resting hand; one report."""
    rng = np.random.default_rng(seed)
    rest_nm = REST_SHARE * load_device().motors.joint_torque_max
    work = Path(tempfile.mkdtemp(prefix="qspm-hand-"))
    script = work / "hand.json"
    events = work / "hand.json.events.jsonl"
    script.write_text(json.dumps({"id": 0}))
    push_rows, free_rows = [], []
    with Running(port, up_args=["--hand", str(script)]) as session:
        keys = Keys(load_config().dev)
        for n in range(1, pushes + 1):
            resting = n % 2 == 0
            push_rows.append(_push(session, keys, script, events, n, rng, rest_nm if resting else 0.0, strategy))
            if progress:
                progress(f"interference: push {n}/{pushes}: {push_rows[-1]['outcome']}")
        for n in range(1, resets + 1):
            resting = n % 2 == 0
            hand = {
                "id": f"free-{n}",
                "rest": (rest_nm * np.array([1.0, -1.0, 1.0]) if resting else np.zeros(3)).tolist(),
            }
            script.write_text(json.dumps(hand))
            time.sleep(0.1)  # the simulator looks at the script every 50 ms
            target = None if n % 2 == 0 else _near_q_c(rng)
            st, _, _ = reset(session, keys, target=target, strategy=strategy)
            free_rows.append(
                {
                    "reset": n,
                    "resting_hand": resting,
                    "phase": st.phase,
                    "error": None if st.error is None else st.error.code,
                    "tube_deviation_deg": None
                    if st.tube_deviation is None
                    else round(math.degrees(st.tube_deviation), 4),
                }
            )
            if progress:
                progress(f"interference: push-free reset {n}/{resets}: {st.phase}")
    return {
        "ok": True,
        "strategy": strategy,
        "rest_nm": round(rest_nm, 4),
        "strength_nm": list(STRENGTH_NM),
        "pushes": push_rows,
        "free": free_rows,
        "summary": {
            "with_resting_hand": _summary(push_rows, free_rows, True),
            "without": _summary(push_rows, free_rows, False),
        },
    }


def _near_q_c(rng: np.random.Generator) -> list[float]:
    return np.radians(np.asarray(Q_C_DEG) + rng.uniform(-REACH_DEG, REACH_DEG, 3)).tolist()


def _push(session, keys: Keys, script: Path, events: Path, n: int, rng, rest_nm: float, strategy: str) -> dict:
    """One move with a push armed: its outcome, the simulator's events, the next reset's."""
    doc = push_script(n, rng, STRENGTH_NM, rest_nm)
    script.write_text(json.dumps(doc))
    time.sleep(0.1)
    target = _near_q_c(rng)
    st, _, _ = reset(session, keys, target=target, strategy=strategy)
    ended = time.monotonic()  # (the simulator's clock too: one monotonic clock per host)
    time.sleep(0.7)  # the hand holds for half a second, then lets go
    seen = [e for e in _read(events) if e.get("id") == n]
    onset = next((e["t"] for e in seen if e["event"] == "push"), None)
    back = next((e["t"] for e in seen if e["event"] == "handed_back"), None)
    script.write_text(json.dumps({"id": f"after-{n}", "rest": doc["rest"]}))
    time.sleep(0.1)
    after, _, _ = reset(session, keys, strategy=strategy)  # from wherever the hand left it
    code = None if st.error is None else st.error.code
    return {
        "push": n,
        "resting_hand": rest_nm > 0,
        "strength_nm": doc["strength_nm"],
        "direction": doc["direction"],
        "outcome": st.phase if code is None else f"{st.phase} {code}",
        "pushed": onset is not None and onset < ended,  # during the move, not after it ended
        "detected": code == "INTERFERENCE",
        "latency_ms": None if onset is None or back is None else round((back - onset) * 1e3, 2),
        "detected_by": None
        if st.error is None
        else ("torque limit" if "torque limit" in st.error.message else "deviation"),
        "excursion_deg": None if st.tube_deviation is None else round(math.degrees(st.tube_deviation), 4),
        "next_reset": after.phase if after.error is None else f"{after.phase} {after.error.code}",
    }


def _read(path: Path) -> list[dict]:
    try:
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    except OSError:
        return []


def _summary(push_rows: list[dict], free_rows: list[dict], resting: bool) -> dict:
    pushes = [r for r in push_rows if r["resting_hand"] == resting and r["pushed"]]
    lat = [r["latency_ms"] for r in pushes if r["detected"] and r["latency_ms"] is not None]
    exc = [r["excursion_deg"] for r in pushes if r["detected"] and r["excursion_deg"] is not None]
    by = {
        k: [r["latency_ms"] for r in pushes if r["detected_by"] == k and r["latency_ms"] is not None]
        for k in ("deviation", "torque limit")
    }
    free = [r for r in free_rows if r["resting_hand"] == resting]
    return {
        "pushes": len(pushes),
        "detected": sum(r["detected"] for r in pushes),
        "missed": [{"strength_nm": r["strength_nm"], "outcome": r["outcome"]} for r in pushes if not r["detected"]],
        "latency_ms": percentiles(lat, 2, with_max=True) if lat else None,
        "latency_ms_by": {
            k: None if not v else {"n": len(v), "p50": round(float(np.median(v)), 2)} for k, v in by.items()
        },
        "detected_by": {k: sum(r["detected_by"] == k for r in pushes) for k in ("deviation", "torque limit")},
        "excursion_deg_max": None if not exc else max(exc),
        "next_reset_done": sum(r["next_reset"] == "done" for r in pushes),
        "push_free_resets": len(free),
        "false_aborts": sum(r["phase"] == "aborted" for r in free),
        "push_free_outcomes": sorted({f"{r['phase']} {r['error'] or ''}".strip() for r in free}),
    }


def main_progress(line: str) -> None:
    print(line, file=sys.stderr, flush=True)
