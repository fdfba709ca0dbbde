"""Delay models of the channel: one registry, each model samples a delay and knows
its distribution.

All delays are in seconds. Randomness comes from a :class:`numpy.random.Generator`
passed in by the caller (built from the configured seed), never global state.
The same classes give the estimator its delay pmf (:meth:`DelayModel.cdf`).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from scipy import stats

from tp_common.files import MAX_CSV_BYTES, FileError, read_text


class DelayModel(ABC):
    """A distribution of one-way delays, in seconds."""

    name: ClassVar[str]
    #: How a table or a figure names the model, and its colour there (r, g, b, 0 to 255).
    label: ClassVar[str]
    colour: ClassVar[tuple[int, int, int]]

    @abstractmethod
    def sample(self, rng: np.random.Generator) -> float:
        """Draw one delay (s, >= 0)."""

    @abstractmethod
    def cdf(self, t_s: np.ndarray) -> np.ndarray:
        """Exact cumulative distribution function at delays ``t_s`` (s)."""

    @property
    @abstractmethod
    def mean_s(self) -> float:
        """Exact mean (s)."""

    @property
    @abstractmethod
    def std_s(self) -> float:
        """Exact standard deviation (s)."""

    @property
    def median_s(self) -> float:
        """The median (s): the smallest delay whose cdf reaches 0.5, by bisection
        on :meth:`cdf` to 1e-12 of the bracket (exact for a step cdf too)."""
        lo, hi = 0.0, max(1e-3, 4.0 * (self.mean_s + self.std_s))
        while float(self.cdf(np.array([hi]))[0]) < 0.5 and hi < 1e4:
            hi *= 2.0
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if float(self.cdf(np.array([mid]))[0]) < 0.5:
                lo = mid
            else:
                hi = mid
        return hi


@dataclass(frozen=True)
class ConstantDelay(DelayModel):
    """Certain delay: every message waits exactly ``delay_s``."""

    delay_s: float
    name: ClassVar[str] = "constant"
    label: ClassVar[str] = "constant"
    colour: ClassVar[tuple[int, int, int]] = (120, 120, 120)

    def sample(self, rng: np.random.Generator) -> float:
        return self.delay_s

    def cdf(self, t_s: np.ndarray) -> np.ndarray:
        return (np.asarray(t_s, dtype=float) >= self.delay_s).astype(float)

    @property
    def mean_s(self) -> float:
        return self.delay_s

    @property
    def std_s(self) -> float:
        return 0.0


@dataclass(frozen=True)
class _ByMoments(DelayModel):
    """A delay model given by its mean and standard deviation (s)."""

    mean: float
    std: float

    @property
    def mean_s(self) -> float:
        return self.mean

    @property
    def std_s(self) -> float:
        return self.std


@dataclass(frozen=True)
class GammaDelay(_ByMoments):
    """Gamma-distributed delay given by its mean and standard deviation (s)."""

    name: ClassVar[str] = "gamma"
    label: ClassVar[str] = "gamma"
    colour: ClassVar[tuple[int, int, int]] = (60, 130, 240)

    @property
    def shape(self) -> float:
        """Gamma shape k = (mean/std)^2."""
        return (self.mean / self.std) ** 2

    @property
    def scale_s(self) -> float:
        """Gamma scale theta = std^2/mean (s)."""
        return self.std**2 / self.mean

    def sample(self, rng: np.random.Generator) -> float:
        return float(rng.gamma(self.shape, self.scale_s))

    def cdf(self, t_s: np.ndarray) -> np.ndarray:
        return np.asarray(stats.gamma.cdf(t_s, self.shape, scale=self.scale_s), dtype=float)


@dataclass(frozen=True)
class GaussianDelay(_ByMoments):
    """Gaussian delay N(mean, std^2) truncated at 0 by resampling.

    A draw below zero is thrown away and drawn again, so the distribution is the
    normal law conditioned on t >= 0 (not clipped: clipping would pile up mass at
    zero delay, which no network shows).
    """

    name: ClassVar[str] = "gaussian"
    label: ClassVar[str] = "Gaussian (truncated at 0)"
    colour: ClassVar[tuple[int, int, int]] = (240, 170, 30)

    def sample(self, rng: np.random.Generator) -> float:
        if self.std == 0.0:
            return max(self.mean, 0.0)
        while True:
            t = float(rng.normal(self.mean, self.std))
            if t >= 0.0:
                return t

    def _truncnorm(self) -> stats.rv_continuous:
        a = (0.0 - self.mean) / self.std
        return stats.truncnorm(a, math.inf, loc=self.mean, scale=self.std)

    def cdf(self, t_s: np.ndarray) -> np.ndarray:
        if self.std == 0.0:
            return (np.asarray(t_s, dtype=float) >= self.mean).astype(float)
        return np.asarray(self._truncnorm().cdf(t_s), dtype=float)

    @property
    def mean_s(self) -> float:
        return self.mean if self.std == 0.0 else float(self._truncnorm().mean())

    @property
    def std_s(self) -> float:
        return 0.0 if self.std == 0.0 else float(self._truncnorm().std())


@dataclass(frozen=True)
class UniformDelay(DelayModel):
    """Delay uniform on ``[low, high]`` (s)."""

    low: float
    high: float
    name: ClassVar[str] = "uniform"
    label: ClassVar[str] = "uniform"
    colour: ClassVar[tuple[int, int, int]] = (40, 200, 80)

    def sample(self, rng: np.random.Generator) -> float:
        return float(rng.uniform(self.low, self.high))

    def cdf(self, t_s: np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, dtype=float)
        if self.high == self.low:
            return (t >= self.low).astype(float)
        return np.clip((t - self.low) / (self.high - self.low), 0.0, 1.0)

    @property
    def mean_s(self) -> float:
        return 0.5 * (self.low + self.high)

    @property
    def std_s(self) -> float:
        return (self.high - self.low) / math.sqrt(12.0)


@dataclass(frozen=True)
class LognormalDelay(_ByMoments):
    """Log-normal delay given by its mean and standard deviation (s)."""

    name: ClassVar[str] = "lognormal"
    label: ClassVar[str] = "log-normal"
    colour: ClassVar[tuple[int, int, int]] = (150, 90, 230)

    @property
    def sigma(self) -> float:
        """Standard deviation of log(t)."""
        return math.sqrt(math.log1p((self.std / self.mean) ** 2))

    @property
    def mu(self) -> float:
        """Mean of log(t)."""
        return math.log(self.mean) - 0.5 * self.sigma**2

    def sample(self, rng: np.random.Generator) -> float:
        return float(rng.lognormal(self.mu, self.sigma))

    def cdf(self, t_s: np.ndarray) -> np.ndarray:
        return np.asarray(stats.lognorm.cdf(t_s, self.sigma, scale=math.exp(self.mu)), dtype=float)


@dataclass(frozen=True)
class ParetoDelay(_ByMoments):
    """Pareto (type I) delay given by its mean and standard deviation (s).

    The heavy tail of netem's ``pareto`` distribution: shape
    ``alpha = 1 + sqrt(1 + (mean/std)^2)`` (> 2, so the variance exists) and
    minimum ``x_m = mean (alpha - 1) / alpha``.
    """

    name: ClassVar[str] = "pareto"
    label: ClassVar[str] = "Pareto (heavy tail)"
    colour: ClassVar[tuple[int, int, int]] = (230, 70, 60)

    @property
    def alpha(self) -> float:
        """Shape."""
        return 1.0 + math.sqrt(1.0 + (self.mean / self.std) ** 2)

    @property
    def x_m(self) -> float:
        """Minimum delay (s)."""
        return self.mean * (self.alpha - 1.0) / self.alpha

    def sample(self, rng: np.random.Generator) -> float:
        return float(self.x_m * (1.0 - rng.random()) ** (-1.0 / self.alpha))

    def cdf(self, t_s: np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, dtype=float)
        with np.errstate(divide="ignore"):
            out = 1.0 - (self.x_m / np.maximum(t, self.x_m)) ** self.alpha
        return np.where(t < self.x_m, 0.0, out)


class TraceDelay(DelayModel):
    """Delays replayed from a trace of measured delays (s).

    ``mode = "loop"`` replays them in order, wrapping around; ``"sample"`` draws
    them independently (with replacement). The distribution is the trace's
    empirical one.
    """

    name: ClassVar[str] = "trace"
    label: ClassVar[str] = "recorded trace"
    colour: ClassVar[tuple[int, int, int]] = (0, 180, 180)

    def __init__(self, delays_s: np.ndarray, mode: str = "loop") -> None:
        d = np.asarray(delays_s, dtype=float).reshape(-1)
        if d.size == 0 or not np.all(np.isfinite(d)) or np.any(d < 0) or np.any(d > MAX_DELAY_S):
            raise ValueError(f"a trace needs at least one delay, each from 0 to {MAX_DELAY_S:g} s")
        if mode not in TRACE_MODES:
            raise ValueError(f"trace mode must be one of {', '.join(TRACE_MODES)}")
        self.delays_s = d
        self.mode = mode
        self._sorted = np.sort(d)
        self._next = 0

    @classmethod
    def from_csv(cls, path: str, mode: str = "loop") -> TraceDelay:
        """Read a trace: one delay (s) per row, first column; a header row is allowed.

        Raises
        ------
        FileError
            The file cannot be read or is larger than
            :data:`~tp_common.files.MAX_CSV_BYTES` (:func:`tp_common.files.read_text`).
        ValueError
            A row that is not a number, or delays :meth:`__init__` refuses.
        """
        rows: list[float] = []
        for i, line in enumerate(read_text(path, MAX_CSV_BYTES).splitlines()):
            cell = line.split(",")[0].strip()
            if not cell:
                continue
            try:
                rows.append(float(cell))
            except ValueError:
                if i == 0:
                    continue  # header
                raise ValueError(f"{path}: row {i + 1}: not a number: {cell!r}") from None
        return cls(np.array(rows), mode)

    def sample(self, rng: np.random.Generator) -> float:
        if self.mode == "sample":
            return float(self.delays_s[rng.integers(self.delays_s.size)])
        d = float(self.delays_s[self._next])
        self._next = (self._next + 1) % self.delays_s.size
        return d

    def cdf(self, t_s: np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, dtype=float)
        return np.searchsorted(self._sorted, t, side="right") / self._sorted.size

    @property
    def mean_s(self) -> float:
        return float(self.delays_s.mean())

    @property
    def std_s(self) -> float:
        return float(self.delays_s.std())


#: Longest delay a model may have as its mean or standard deviation, or draw (s).
MAX_DELAY_S = 3600.0

#: Ways a trace is replayed.
TRACE_MODES = ("loop", "sample")

#: Registry of delay models by their configuration name: each entry is its
#: class (the factory, through :func:`make_delay`), which carries its ``label``
#: and ``colour``.
DELAY_MODELS: dict[str, type[DelayModel]] = {
    m.name: m
    for m in (
        ConstantDelay,
        GammaDelay,
        GaussianDelay,
        UniformDelay,
        LognormalDelay,
        ParetoDelay,
        TraceDelay,
    )
}


def make_delay(
    model: str,
    mean_s: float = 0.0,
    std_s: float = 0.0,
    *,
    shape: float = 0.0,
    scale_s: float = 0.0,
    trace_file: str = "",
    trace_mode: str = "loop",
) -> DelayModel:
    """Build a delay model from its configuration name and parameters (s).

    Most models are given by their mean and standard deviation; a gamma may be
    given by ``shape`` and ``scale_s`` instead, and a trace by its file.

    Raises
    ------
    ValueError
        If the name is unknown or the parameters are impossible for the model.
    """
    if model not in DELAY_MODELS:
        raise ValueError(f"unknown delay model (known: {', '.join(sorted(DELAY_MODELS))})")
    values = (mean_s, std_s, shape, scale_s)
    if not all(math.isfinite(v) for v in values):
        raise ValueError("parameters must be finite")
    if any(v < 0.0 for v in values):
        raise ValueError("parameters must be >= 0")
    if model == "trace":
        if not trace_file:
            raise ValueError("a trace delay needs trace_file")
        try:
            return TraceDelay.from_csv(trace_file, trace_mode)
        except FileError as exc:
            raise ValueError(f"cannot read trace_file: {exc.reason}") from None
    try:
        built = _make_parametric(model, mean_s, std_s, shape, scale_s)
        # Parameters in range one by one can still make a model whose derived
        # parameters overflow, or that draws inf or nan (e.g. a tiny mean with a
        # huge std): such a model would hold messages forever or break the
        # release order, so it is refused here, once, for every caller.
        probe = np.random.default_rng(0)
        moments = (built.mean_s, built.std_s)
        draws = [built.sample(probe) for _ in range(16)]
    except ArithmeticError:
        raise ValueError("parameters out of range") from None
    if not all(math.isfinite(v) and 0.0 <= v <= MAX_DELAY_S for v in (*moments, *draws)):
        raise ValueError(f"the delay's mean, std and draws must be finite and <= {MAX_DELAY_S} s")
    return built


def _make_parametric(
    model: str, mean_s: float, std_s: float, shape: float, scale_s: float
) -> DelayModel:
    if model == "constant":
        if std_s != 0.0:
            raise ValueError("a constant delay has std 0")
        return ConstantDelay(mean_s)
    if model == "gamma" and (shape > 0.0 or scale_s > 0.0):
        if not (shape > 0.0 and scale_s > 0.0):
            raise ValueError("a gamma by shape and scale needs both > 0")
        mean_s, std_s = shape * scale_s, math.sqrt(shape) * scale_s
    if model == "gaussian":
        return GaussianDelay(mean_s, std_s)
    if model == "uniform":
        half = math.sqrt(3.0) * std_s
        if mean_s - half < 0.0:
            raise ValueError("a uniform delay needs mean >= sqrt(3) std (no negative delays)")
        return UniformDelay(mean_s - half, mean_s + half)
    if mean_s <= 0.0 or std_s <= 0.0:
        raise ValueError(f"a {model} delay needs mean > 0 and std > 0")
    if model == "gamma":
        return GammaDelay(mean_s, std_s)
    if model == "lognormal":
        return LognormalDelay(mean_s, std_s)
    if model == "pareto":
        return ParetoDelay(mean_s, std_s)
    # A registered model with no branch here is a defect, not a Pareto.
    raise ValueError(f"no parametric build for delay model {model!r}")
