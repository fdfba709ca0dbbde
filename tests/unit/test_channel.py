"""The channel's models on their own: delay models match their parameters, loss
models their rates, the impairer is seeded, FIFO and reordering, the bandwidth
cap, per-robot random streams and the ``--robots`` flag."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from channel.__main__ import robot_ids
from channel.node import Impairer, link_rngs
from tp_common.config import ConfigError, LinkConfig, parse_config
from tp_common.model.delays import DELAY_MODELS, DelayModel, TraceDelay, make_delay
from tp_common.model.loss import make_loss

N_SAMPLES = 20000


def _ks(samples: np.ndarray, model: DelayModel) -> float:
    """Kolmogorov-Smirnov distance between samples and the model's exact cdf."""
    x = np.sort(samples)
    F = model.cdf(x)
    n = len(x)
    return float(max(np.max(np.arange(1, n + 1) / n - F), np.max(F - np.arange(n) / n)))


MODELS = {
    "constant": make_delay("constant", 0.05),
    "gamma": make_delay("gamma", 0.1, 0.02),
    "gamma_shape_scale": make_delay("gamma", shape=25.0, scale_s=0.004),
    "gaussian": make_delay("gaussian", 0.1, 0.01),
    "gaussian_truncated": make_delay("gaussian", 0.01, 0.01),
    "uniform": make_delay("uniform", 0.1, 0.02),
    "lognormal": make_delay("lognormal", 0.1, 0.03),
    "pareto": make_delay("pareto", 0.1, 0.05),
}


@pytest.mark.parametrize("name", list(MODELS))
def test_delay_model_moments_and_distribution(name: str) -> None:
    model = MODELS[name]
    rng = np.random.default_rng(42)
    x = np.array([model.sample(rng) for _ in range(N_SAMPLES)])
    assert np.all(x >= 0.0)
    se = model.std_s / math.sqrt(N_SAMPLES)
    assert abs(x.mean() - model.mean_s) <= 5 * se + 1e-12
    if name == "pareto":  # heavy tail: the sample std converges slowly
        assert x.std() == pytest.approx(model.std_s, rel=0.3)
    else:
        assert x.std() == pytest.approx(model.std_s, rel=0.05, abs=1e-12)
    if model.std_s > 0:
        assert _ks(x, model) < 0.015  # a perfect sampler gives about 0.006 at this n


def test_gamma_by_moments_and_by_shape_scale_agree() -> None:
    a, b = MODELS["gamma"], MODELS["gamma_shape_scale"]
    assert (a.mean_s, a.std_s) == pytest.approx((b.mean_s, b.std_s))


def test_truncated_gaussian_resamples_rather_than_clipping() -> None:
    model = MODELS["gaussian_truncated"]
    rng = np.random.default_rng(1)
    x = np.array([model.sample(rng) for _ in range(N_SAMPLES)])
    assert np.mean(x == 0.0) == 0.0  # no pile-up at zero, as clipping would give
    expected = stats.truncnorm(-1.0, np.inf, loc=0.01, scale=0.01)
    assert model.mean_s == pytest.approx(expected.mean())


def test_trace_replays_in_order_or_sampled(tmp_path: Path) -> None:
    f = tmp_path / "trace.csv"
    f.write_text("delay_s\n0.10\n0.20\n0.15\n")
    loop = TraceDelay.from_csv(str(f), "loop")
    rng = np.random.default_rng(0)
    assert [loop.sample(rng) for _ in range(5)] == [0.10, 0.20, 0.15, 0.10, 0.20]
    sampled = make_delay("trace", trace_file=str(f), trace_mode="sample")
    draws = {sampled.sample(rng) for _ in range(200)}
    assert draws == {0.10, 0.20, 0.15}
    assert sampled.cdf(np.array([0.12]))[0] == pytest.approx(1 / 3)
    bad = tmp_path / "bad.csv"
    bad.write_text("delay_s\n0.1\nabc\n")
    with pytest.raises(ValueError, match="row 3"):
        TraceDelay.from_csv(str(bad))


def test_models_that_would_hold_messages_forever_are_refused() -> None:
    for args in (("constant", 1e308), ("gamma", 1e-300, 1e300), ("lognormal", 1e-300, 1e300),
                 ("pareto", 0.1, 1e300), ("gaussian", 0.1, 1e5)):  # fmt: skip
        with pytest.raises(ValueError):
            make_delay(*args)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        make_delay("gamma", shape=1e-300, scale_s=1e300)


def test_every_registered_model_is_tested() -> None:
    assert set(DELAY_MODELS) == {m.split("_")[0] for m in MODELS} | {"trace"}
    # Each name builds its own class, not another model's (a fall-through).
    for name, model in MODELS.items():
        assert type(model) is DELAY_MODELS[name.split("_")[0]], name


def test_loss_rates() -> None:
    rng = np.random.default_rng(3)
    bern = make_loss("bernoulli", 0.1, 0, 1, 0, 1)
    assert np.mean([bern.lost(rng) for _ in range(50000)]) == pytest.approx(0.1, abs=0.005)
    ge = make_loss("gilbert_elliott", 0, 0.01, 0.1, 0.0, 1.0)  # bursts of ~10 lost
    seq = np.array([ge.lost(rng) for _ in range(200000)])
    assert seq.mean() == pytest.approx(ge.rate, rel=0.1)
    starts = np.flatnonzero(np.diff(seq.astype(int)) == 1)
    ends = np.flatnonzero(np.diff(seq.astype(int)) == -1)
    n = min(len(starts), len(ends))
    burst = (
        np.mean(ends[1:n] - starts[: n - 1])
        if ends[0] < starts[0]
        else np.mean(ends[:n] - starts[:n])
    )
    assert burst == pytest.approx(1 / 0.1, rel=0.15)  # mean burst 1/r, as gemodel


def _link(**over: object) -> LinkConfig:
    table: dict[str, object] = {"delay": {"model": "gamma", "mean_s": 0.05, "std_s": 0.02}}
    table.update(over)
    return parse_config({"channel": {"downlink": table}}).channel.downlink


def test_impairer_is_reproducible_for_a_seed() -> None:
    cfg = _link(loss={"model": "bernoulli", "prob": 0.2}, duplicate_prob=0.1)

    def run(seed: int) -> list[list[float]]:
        imp = Impairer(cfg, np.random.default_rng(seed))
        return [imp.admit(i * 0.002, "pose", 80, 1) for i in range(2000)]

    assert run(5) == run(5)
    assert run(5) != run(6)
    out = run(5)
    assert 0.15 < sum(not t for t in out) / len(out) < 0.25
    assert 0.05 < sum(len(t) == 2 for t in out) / len(out) < 0.15


def test_fifo_never_reorders_and_reorder_does() -> None:
    for reorder in (True, False):
        imp = Impairer(_link(reorder=reorder), np.random.default_rng(1))
        targets = [imp.admit(i * 0.001, "pose", 80, 1)[0] for i in range(2000)]
        overtaken = int(np.sum(np.diff(targets) < 0))
        if reorder:
            assert overtaken > 100
        else:
            assert overtaken == 0


def test_bandwidth_cap_serialises_bulk_data_only() -> None:
    imp = Impairer(
        _link(bandwidth_bytes_per_s=100_000.0, delay={"model": "constant", "mean_s": 0.0}),
        np.random.default_rng(1),
    )
    frames = [imp.admit(0.0, "camera", 10_000, 5)[0] for _ in range(5)]
    assert frames == pytest.approx([0.1, 0.2, 0.3, 0.4, 0.5])  # 10 kB at 100 kB/s each
    assert imp.admit(0.0, "cmd_vel", 10_000, 0) == [0.0]  # control traffic is not held


def test_robot_streams_depend_only_on_the_seed_and_the_robot() -> None:
    def draws(seed: int, robot: str) -> list[float]:
        rngs = link_rngs(seed, robot)
        return [float(rngs[d].random()) for d in ("downlink", "uplink") for _ in range(3)]

    assert draws(7, "robot1") == draws(7, "robot1")
    assert draws(7, "robot1") != draws(7, "robot2")
    assert draws(7, "robot1") != draws(8, "robot1")
    down, up = draws(7, "robot1")[:3], draws(7, "robot1")[3:]
    assert down != up


def test_robots_flag() -> None:
    assert robot_ids(None) == ()
    assert robot_ids(["r1,r2", "r3", "r1"]) == ("r1", "r2", "r3")
    assert robot_ids(["*"]) is None
    for bad in (["r1,*"], ["a/b"], ["r1,,r2"], ["x$y"]):
        with pytest.raises(ConfigError, match="--robots"):
            robot_ids(bad)


def test_nothing_overtakes_a_message_the_release_thread_is_releasing() -> None:
    """A message due at once may be forwarded by its receiver only when the release
    thread is not still publishing an earlier one (equal delays never reorder)."""
    import threading
    import time

    from channel.scheduler import Scheduler

    sched = Scheduler()
    started, finish = threading.Event(), threading.Event()

    def slow_release() -> None:
        started.set()
        finish.wait(5.0)

    try:
        sched.schedule(time.monotonic(), slow_release)
        assert started.wait(5.0)
        assert not sched.due_now(time.monotonic())  # the earlier one is being released
        finish.set()
        deadline = time.monotonic() + 5.0
        while not sched.due_now(time.monotonic()) and time.monotonic() < deadline:
            time.sleep(0.001)
        assert sched.due_now(time.monotonic())
    finally:
        finish.set()
        sched.close()
