"""Admission control for reset requests (services/admission.py) and the feed's inter-arrival
distribution (services/feed_timing.py): properties against simple models."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.admission import ANONYMOUS, Admission, TokenBucket, source_of
from services.feed_timing import BIN_S, FeedTiming


def test_a_burst_passes_where_a_minimum_spacing_would_drop_it():
    """A client's burst (a retry the instant a refusal comes back) is let through whole."""
    adm = Admission(rate_per_s=10, burst=5, total_rate_per_s=100, total_burst=100)
    assert all(adm.admit("a", 0.0001 * i).admitted for i in range(5))
    refused = adm.admit("a", 0.001)
    assert not refused.admitted and refused.answer and 0 < refused.retry_after_s <= 0.1
    assert adm.admit("a", 0.001 + refused.retry_after_s + 1e-9).admitted  # as the answer said


def test_one_clients_flood_leaves_another_clients_bucket_full():
    adm = Admission(rate_per_s=10, burst=5, total_rate_per_s=1000, total_burst=1000)
    flood = [adm.admit("flooder", i * 1e-5) for i in range(2000)]
    assert sum(v.admitted for v in flood) == 5
    assert all(adm.admit("other", 0.03 + i * 1e-4).admitted for i in range(5))


def test_refusals_are_answered_up_to_the_budget_then_counted():
    adm = Admission(rate_per_s=1, burst=1, total_rate_per_s=100, total_burst=100, answers_per_s=3)
    verdicts = [adm.admit("a", i * 1e-4) for i in range(10)]
    assert [v.admitted for v in verdicts] == [True] + [False] * 9
    assert sum(v.answer for v in verdicts) == 3 and adm.refused == 9 and adm.unanswered == 6
    assert adm.admit("a", 1.5).admitted  # a new second, a new token


def test_made_up_sources_are_bounded_by_the_total_and_by_memory():
    adm = Admission(rate_per_s=10, burst=5, total_rate_per_s=50, total_burst=30, max_sources=64)
    admitted = sum(adm.admit(f"forged-{i}", i * 1e-5).admitted for i in range(5000))
    assert 30 <= admitted <= 30 + 50 * 5000e-5 + 1 and len(adm.sources) == 64  # the total bucket, refilling


def test_bad_settings_are_refused():
    with pytest.raises(ValueError):
        Admission(rate_per_s=0)
    with pytest.raises(ValueError):
        Admission(answers_per_s=-1)


def test_a_sample_without_source_info_is_anonymous():
    class Sample:
        source_info = None

    assert source_of(Sample()) == ANONYMOUS


@settings(max_examples=200, deadline=None)
@given(
    rate=st.floats(0.5, 50),
    burst=st.integers(1, 30),
    gaps=st.lists(st.floats(0, 0.5), min_size=1, max_size=300),
)
def test_a_bucket_never_admits_more_than_its_burst_plus_its_rate(rate, burst, gaps):
    """Over any prefix of any arrival sequence: admitted <= burst + rate * elapsed."""
    bucket, now, admitted = TokenBucket(rate, burst, 0.0), 0.0, 0
    for gap in gaps:
        now += gap
        if bucket.has(now):
            bucket.take()
            admitted += 1
        assert admitted <= burst + rate * now + 1e-9


@settings(max_examples=100, deadline=None)
@given(gaps=st.lists(st.floats(1e-4, 0.3), min_size=2, max_size=2000))
def test_the_feeds_quantiles_are_numpys_to_a_bin(gaps):
    timing, now = FeedTiming(), 0.0
    timing.arrived(now)
    for gap in gaps:
        now += gap
        timing.arrived(now)
    s = timing.summary()
    measured = np.diff(np.concatenate([[0.0], np.cumsum(gaps)]))
    assert s["n"] == len(gaps) and s["max_ms"] == round(measured.max() * 1e3, 2)
    for name, q in (("p50", 0.5), ("p99", 0.99)):
        exact = np.quantile(measured, q, method="inverted_cdf") * 1e3
        assert exact - 0.011 <= s[name + "_ms"] <= exact + BIN_S * 1e3 + 0.011, (name, exact, s)
    assert abs(s["over_25ms"] - int((measured >= 0.025).sum())) <= int((np.abs(measured - 0.025) < BIN_S).sum())


def test_a_restart_forgets_the_start_up():
    timing = FeedTiming()
    for t in (0.0, 0.2, 0.205):  # a 200 ms pause while the service started
        timing.arrived(t)
    timing.restart()
    for t in (1.0, 1.005, 1.010):
        timing.arrived(t)
    s = timing.summary()
    assert s["n"] == 2 and s["max_ms"] <= 5.01
