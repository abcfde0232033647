"""The stop arbiter alone: every pair of stop sources raced with threads at a barrier, a
refusal's take waiting for a stop under way, and sequences of puts and takes against a model."""

from __future__ import annotations

import threading
import time

from hypothesis import given, settings
from hypothesis import strategies as st

from schemas.messages import Estop
from services.motor_events import TubeStop, WatchdogStop
from services.stop_arbiter import ORDER, PRIORITY, StopArbiter

TRIALS = 200
MAKE = {
    Estop: lambda why="race": Estop(reason=why),
    WatchdogStop: lambda why="stale": WatchdogStop(why),
    TubeStop: lambda why="left its tube": TubeStop(why),
}


def _race(*jobs) -> None:
    """Run the jobs on threads released together by a barrier; bounded waits."""
    barrier = threading.Barrier(len(jobs))
    errors: list[BaseException] = []

    def run(job) -> None:
        try:
            barrier.wait(timeout=5)
            job()
        except BaseException as exc:  # noqa: BLE001 - the test reports it
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(job,)) for job in jobs]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=5)
    assert not errors, errors
    assert not any(t.is_alive() for t in threads)


def test_the_priority_is_e_stop_then_watchdog_then_monitor():
    assert ORDER == (Estop, WatchdogStop, TubeStop)
    assert [cause for _, cause, _ in PRIORITY] == ["ESTOP", "STALE_STATE", "TUBE_EXCEEDED / INTERFERENCE"]


def test_every_pair_of_sources_raced_loses_no_stop_and_takes_them_in_order():
    pairs = [(a, b) for i, a in enumerate(ORDER) for b in ORDER[i + 1 :]]
    for a, b in pairs:
        for trial in range(TRIALS):
            arbiter = StopArbiter()
            first, second = (a, b) if trial % 2 else (b, a)
            # one by put (an e-stop's callback), the other by stop (a quick stop and its verdict)
            _race(
                lambda k=first, arb=arbiter: arb.put(MAKE[k]()),
                lambda k=second, arb=arbiter: arb.stop(k, lambda: time.sleep(0), MAKE[k]),
            )
            taken = [type(s) for s in arbiter.take()]
            assert taken == [k for k in ORDER if k in (a, b)], (a, b, trial, taken)
            assert arbiter.take() == [] and not arbiter.pending()


def test_a_take_during_a_stop_waits_for_its_verdict():
    """The control thread's take after a target was refused by a quick stop's latch: the stop
    is still under way on the other thread (its quick stop written, its verdict not yet put);
    the take waits for it and finds it."""
    for kind in ORDER:
        arbiter = StopArbiter()
        started = threading.Event()

        def quick_stop(started=started) -> None:
            started.set()
            time.sleep(0.02)

        maker = threading.Thread(target=arbiter.stop, args=(kind, quick_stop, MAKE[kind]))
        maker.start()
        assert started.wait(timeout=5)
        taken = arbiter.take()
        maker.join(timeout=5)
        assert [type(s) for s in taken] == [kind]


def test_two_threads_seeing_the_same_trip_make_one_stop():
    for _ in range(TRIALS):
        arbiter, writes = StopArbiter(), []
        stop = arbiter.stop
        _race(*[lambda s=stop, w=writes: s(TubeStop, lambda: w.append(1), MAKE[TubeStop]) for _ in range(2)])
        assert len(writes) == 1 and len(arbiter.take()) == 1


@settings(max_examples=200, deadline=None)
@given(st.lists(st.one_of(st.sampled_from(ORDER), st.none()), max_size=30))
def test_puts_and_takes_match_the_model(ops):
    """None takes; a kind puts one of it. The model: at most one of each kind pending (the
    first: it is the cause), taken in ORDER."""
    arbiter, model = StopArbiter(), {}
    for n, op in enumerate(ops):
        if op is None:
            got = arbiter.take()
            assert got == [model.pop(k) for k in ORDER if k in model]
        else:
            stop = MAKE[op](str(n))
            assert arbiter.put(stop) == (op not in model)
            model.setdefault(op, stop)
