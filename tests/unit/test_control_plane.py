"""The control plane's rate limits on their own: the token bucket, the keyed buckets
that bound a requester who invents ids, and the log throttle."""

from __future__ import annotations

from tp_common.ratelimit import KeyedBuckets, LogThrottle, TokenBucket


def test_token_bucket_admits_its_rate_and_burst() -> None:
    b = TokenBucket(rate_per_s=10.0, burst=5)
    assert [b.take(0.0) for _ in range(7)] == [True] * 5 + [False] * 2
    assert b.take(0.1) and not b.take(0.1)  # one token back after 0.1 s
    admitted = sum(b.take(1.0 + k * 0.001) for k in range(1000))  # 1,000/s for 1 s
    assert 10 <= admitted <= 16  # the rate, plus what the burst refilled


def test_keyed_buckets_bound_each_key_and_the_total() -> None:
    kb = KeyedBuckets(rate_per_s=1.0, burst=2, total_rate_per_s=5.0)
    assert [kb.take("a", 0.0) for _ in range(3)] == [True, True, False]
    # A requester that invents a new id every time is stopped by the shared bucket.
    fresh = sum(kb.take(f"id-{k}", 0.0) for k in range(1000))
    assert fresh == 3  # the shared bucket holds max(burst, total rate) = 5, a took 2
    assert not kb.take("b", 0.0)


def test_log_throttle_holds_back_repeats_and_counts_them(caplog) -> None:  # type: ignore[no-untyped-def]
    import logging

    throttle = LogThrottle(logging.getLogger("t"), interval_s=1.0)
    with caplog.at_level(logging.WARNING, "t"):
        logged = [throttle.log(logging.WARNING, "k", k * 0.01, "line %d", k) for k in range(250)]
    assert sum(logged) == 3  # at 0, 1 and 2 s
    assert throttle.suppressed == 247
    assert "99 more like it held back" in caplog.records[1].getMessage()
