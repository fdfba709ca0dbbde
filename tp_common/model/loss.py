"""Loss models of the channel (netem parity): none, Bernoulli, Gilbert–Elliott bursts.

Each model decides, message by message, whether a message is lost, drawing from
the :class:`numpy.random.Generator` it is given (the configured seed), and knows
its long-run loss rate for tests.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np


class LossModel(ABC):
    """Decides which messages a link loses."""

    name: ClassVar[str]

    @abstractmethod
    def lost(self, rng: np.random.Generator) -> bool:
        """Whether the next message is lost."""

    @property
    @abstractmethod
    def rate(self) -> float:
        """Long-run fraction of messages lost."""


@dataclass
class NoLoss(LossModel):
    """A link that loses nothing."""

    name: ClassVar[str] = "none"

    def lost(self, rng: np.random.Generator) -> bool:
        return False

    @property
    def rate(self) -> float:
        return 0.0


@dataclass
class BernoulliLoss(LossModel):
    """Each message lost independently with probability ``prob``."""

    prob: float
    name: ClassVar[str] = "bernoulli"

    def lost(self, rng: np.random.Generator) -> bool:
        return bool(rng.random() < self.prob)

    @property
    def rate(self) -> float:
        return self.prob


@dataclass
class GilbertElliottLoss(LossModel):
    """Two-state burst loss, as netem's ``loss gemodel p r 1-h 1-k``.

    The link is Good or Bad; before each message it moves Good→Bad with
    probability ``p`` and Bad→Good with probability ``r``; a message is lost
    with probability ``1 - h`` in Bad and ``1 - k`` in Good.
    """

    p: float
    r: float
    h: float
    k: float
    bad: bool = field(default=False)
    name: ClassVar[str] = "gilbert_elliott"

    def lost(self, rng: np.random.Generator) -> bool:
        if self.bad:
            if rng.random() < self.r:
                self.bad = False
        elif rng.random() < self.p:
            self.bad = True
        keep = self.h if self.bad else self.k
        return bool(rng.random() >= keep)

    @property
    def rate(self) -> float:
        if self.p + self.r == 0.0:
            return 1.0 - self.k
        pi_bad = self.p / (self.p + self.r)
        return pi_bad * (1.0 - self.h) + (1.0 - pi_bad) * (1.0 - self.k)


#: Registry of loss models by their configuration name.
LOSS_MODELS: dict[str, type[LossModel]] = {
    m.name: m for m in (NoLoss, BernoulliLoss, GilbertElliottLoss)
}


def make_loss(model: str, prob: float, p: float, r: float, h: float, k: float) -> LossModel:
    """Build a loss model from its configuration name and parameters.

    Raises
    ------
    ValueError
        If the name is unknown or a parameter is not a probability.
    """
    if model not in LOSS_MODELS:
        raise ValueError(f"unknown loss model (known: {', '.join(sorted(LOSS_MODELS))})")
    for value in (prob, p, r, h, k):
        if not 0.0 <= value <= 1.0:
            raise ValueError("loss parameters are probabilities in [0, 1]")
    if model == "none":
        return NoLoss()
    if model == "bernoulli":
        return BernoulliLoss(prob)
    return GilbertElliottLoss(p, r, h, k)
