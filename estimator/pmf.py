"""Delay pmfs per tick, for the AS-EKF's uncertain-lag mode.

A delay model is anything with an exact ``cdf(t_s)`` (the channel's delay
models are); it is binned into ticks of ``1/rate_hz`` with lag ``i`` covering
delays in ``[(i - 1/2)/rate, (i + 1/2)/rate)`` (the rounding the operator uses to
turn a measured age into a lag), truncated at the horizon and renormalised.
When the model is not known in advance, :class:`OnlinePmf` learns it from the
lags of stamped arrivals.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

Cdf = Callable[[np.ndarray], np.ndarray]


def pmf_from_cdf(cdf: Cdf, rate_hz: float, horizon_steps: int) -> np.ndarray:
    """Probability of each lag 0..N (ticks) of a delay with distribution ``cdf``.

    Returns
    -------
    (N+1,) pmf summing to 1 (the mass beyond the horizon is dropped).
    """
    edges = (np.arange(horizon_steps + 2) - 0.5) / rate_hz
    edges[0] = -math.inf
    F = np.asarray(cdf(edges), dtype=float)
    F[0] = 0.0
    p = np.clip(np.diff(F), 0.0, None)
    total = p.sum()
    if total <= 0.0:
        raise ValueError("the delay has no mass within the horizon")
    return p / total


def horizon_from_cdf(
    cdf: Cdf, rate_hz: float, quantile: float = 0.999, max_steps: int = 10000
) -> int:
    """The smallest horizon N (ticks) whose lags hold ``quantile`` of the delay."""
    t = (np.arange(max_steps + 1) + 0.5) / rate_hz
    F = np.asarray(cdf(t), dtype=float)
    idx = np.flatnonzero(F >= quantile)
    if idx.size == 0:
        raise ValueError(f"the delay's {quantile} quantile is beyond {max_steps} ticks")
    return int(idx[0])


def pmf_from_samples(lags: np.ndarray, horizon_steps: int) -> np.ndarray:
    """Empirical pmf (N+1,) of measured lags (ticks); lags beyond N are dropped."""
    lags = np.asarray(lags, dtype=int)
    lags = lags[(lags >= 0) & (lags <= horizon_steps)]
    if lags.size == 0:
        raise ValueError("no lag within the horizon")
    counts = np.bincount(lags, minlength=horizon_steps + 1).astype(float)
    return counts / counts.sum()


class OnlinePmf:
    """A delay pmf learned from stamped arrivals: a histogram with forgetting.

    Each observed lag adds weight 1; all weights decay by ``forgetting`` per
    observation, so the pmf follows a delay that changes (an effective memory of
    ``1/(1 - forgetting)`` arrivals). A small uniform prior keeps every lag
    possible before it has been seen.

    Parameters
    ----------
    horizon_steps : N; lags 0..N are tracked, others ignored.
    forgetting : decay per observation, in (0, 1].
    prior_weight : total weight of the uniform prior.
    """

    def __init__(self, horizon_steps: int, forgetting: float = 0.999, prior_weight: float = 1.0):
        if not 0.0 < forgetting <= 1.0:
            raise ValueError("forgetting must be in (0, 1]")
        self.N = int(horizon_steps)
        self.forgetting = forgetting
        self._w = np.full(self.N + 1, prior_weight / (self.N + 1))
        self._scale = 1.0  # weights are stored divided by the decay so far

    def observe(self, lag_steps: int) -> None:
        """Record the lag (ticks) of one arrival."""
        if not 0 <= lag_steps <= self.N:
            return
        self._scale /= self.forgetting
        if self._scale > 1e100:  # renormalise before overflow
            self._w /= self._scale
            self._scale = 1.0
        self._w[lag_steps] += self._scale

    @property
    def pmf(self) -> np.ndarray:
        """The current pmf (N+1,)."""
        return self._w / self._w.sum()
