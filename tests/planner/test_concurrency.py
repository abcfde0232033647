"""One Planner shared by several threads gives exactly what it gives one thread.

The planner service answers plan queries from Zenoh's callback threads while other requests
run; every planner call must be safe to run concurrently (the FCL objects of the final
clearance check were once shared and moved by every call)."""

from __future__ import annotations

import json
import sys
import threading

import msgspec
import numpy as np
import pytest

from planner.api import PlanRequest

pytestmark = pytest.mark.timeout(240)


def _requests(planner, n=41):  # n prime, so every stride above is a permutation
    rng = np.random.default_rng(8)
    starts = planner.aspect.sample_boundary(n, rng, checker=planner.checker)
    reqs = []
    for k, q0 in enumerate(starts):
        # Every planner, so each code path runs concurrently; RRT-Connect with a seed and a
        # generous timeout, so its path does not depend on how busy the machine is.
        name = ("direct", "heuristic", "rrtconnect", "geodesic")[k % 4]
        reqs.append(PlanRequest(q0, planner=name, timeout=20.0, seed=k))
    return reqs


def _race(worker, threads: int = 4, timeout: float = 120) -> None:
    """worker(0..threads-1) at once, switching threads as often as the interpreter can, so
    that races show at once."""
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        pool = [threading.Thread(target=worker, args=(t,)) for t in range(threads)]
        for th in pool:
            th.start()
        for th in pool:
            th.join(timeout=timeout)
    finally:
        sys.setswitchinterval(old)


def _fingerprint(res) -> str:
    d = msgspec.to_builtins(res.reply())
    for timing in ("search_ms", "certify_ms", "wall_ms"):
        d.pop(timing, None)  # timings differ, everything else must not
    return json.dumps(d, sort_keys=True)


def test_four_threads_get_the_single_thread_certificates(planner):
    reqs = _requests(planner)
    single = [_fingerprint(planner.plan(r)) for r in reqs]
    assert sum('"ok": true' in s for s in single) >= len(reqs) // 2  # mostly certified paths
    results: dict[int, list[str]] = {}
    errors: list[BaseException] = []

    def worker(t: int) -> None:
        try:
            n = len(reqs)
            order = [(i * (2 * t + 1) + 5 * t) % n for i in range(n)]  # a different order per thread
            out = [None] * len(reqs)
            for _ in range(2):
                for i in order:
                    out[i] = _fingerprint(planner.plan(reqs[i]))
            results[t] = out
        except BaseException as exc:  # surfaced below
            errors.append(exc)

    _race(worker, timeout=200)
    assert not errors, errors
    assert sorted(results) == [0, 1, 2, 3]
    for t, out in results.items():
        for i, (a, b) in enumerate(zip(single, out)):
            assert a == b, f"thread {t}, request {i} ({reqs[i].planner}): {a} != {b}"


def test_the_seed_belongs_to_the_request(planner):
    """Same request and seed: same path, however many other plans ran in between; another
    seed: another RRT-Connect path (seeds 11 and 12 give different ones, deterministically)."""
    q0 = np.radians([-59.4, 10.8, -52.0])  # Table 1 trial 3: only sampling planners reach it

    def rrt(seed):
        res = planner.plan(PlanRequest(q0, planner="rrtconnect", timeout=10.0, seed=seed))
        assert res.ok, res.error
        return res.waypoints

    first = rrt(11)
    for s in (12, 13):
        rrt(s)
    assert np.array_equal(first, rrt(11))
    assert not np.array_equal(first, rrt(12))
    # No seed: derived from the request, so it is reproducible too.
    a = planner.plan(PlanRequest(q0, planner="rrtconnect", timeout=10.0))
    planner.plan(PlanRequest(q0, planner="rrtconnect", timeout=10.0, seed=99))
    b = planner.plan(PlanRequest(q0, planner="rrtconnect", timeout=10.0))
    assert np.array_equal(a.waypoints, b.waypoints)


def test_fcl_distances_from_four_threads_are_exact(checker, aspect):
    """The FCL back-end moves its capsules to each state: threads must not move each other's
    (with one shared set, about 1 in 3 of these calls returned another thread's distances)."""
    cm = checker.collision
    rng = np.random.default_rng(1)
    cells = rng.choice(aspect.cells, 64, replace=False)
    q = aspect.centre(np.stack(np.unravel_index(cells, aspect.shape), axis=1))
    r, _ = checker.kin.fk_newton(q, aspect.seeds(q)[0])
    pairs = np.arange(len(cm.pairs))
    expected = [cm.fcl_pairs(q[k], r[k], pairs) for k in range(len(q))]
    wrong: list[tuple[int, int]] = []

    def worker(t: int) -> None:
        for _ in range(10):
            for i in range(len(q)):
                k = (i * (2 * t + 1) + t) % len(q)
                if not np.array_equal(cm.fcl_pairs(q[k], r[k], pairs), expected[k]):
                    wrong.append((t, k))

    _race(worker, timeout=120)
    assert not wrong, f"{len(wrong)} calls saw another thread's capsules"
