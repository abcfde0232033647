"""`qspm bench soak`, its CI run: a short soak on a lab stack of its own (mutual TLS), with
floods of hostile puts from another operator's session; every reset it sent was answered
and the reset after each flood was done; the motor service's feed came as a distribution."""

from __future__ import annotations

import json

import pytest

from tests.conftest import run_cli

pytestmark = pytest.mark.timeout(400)


def test_a_short_soak_answers_every_reset_and_measures_the_feed():
    proc = run_cli(
        "bench", "soak", "--seconds", "25", "--flood-every", "10", "--flood-n", "300", "--busy", "0",
        "--port", "17478", "--json", timeout=360,
    )  # fmt: skip
    assert proc.returncode in (0, 1), proc.stderr  # 1: a target missed (the figures say which)
    out = json.loads(proc.stdout)
    assert out["resets"] >= 3 and out["floods"] >= 1, out
    assert out["unanswered"] == 0 and out["targets"]["no_unanswered"], out
    assert out["after_flood"] and all(r == "done" for r in out["after_flood"]), out
    feed = out["feed"]
    assert feed["n"] > 1000 and 0 < feed["p50_ms"] <= feed["p99_ms"] <= feed["p99_99_ms"] <= feed["max_ms"], feed
    assert out["beside"]["reader_samples"] > 0 and out["beside"]["plan_answers"] > 0, out["beside"]
    assert set(out["targets"]) == {
        "max_inter_arrival_25ms", "no_watchdog_stop", "no_unanswered", "every_reset_after_a_flood_done",
    }  # fmt: skip
