"""One direction of the emulated network, without Zenoh and without a clock: what
the channel decides for each message, and the order it releases them in.

The live channel (:mod:`channel.node`) and the offline lab (:mod:`tp_lab`) both
use this module, so a scenario behaves the same in both:

* :class:`Impairer` decides, for a message received at a given time, whether it
  is lost, whether it is duplicated, and when each copy is due (delay, FIFO or
  reordering, bandwidth). The decisions are listed in :mod:`channel.node`.
* :class:`SimulatedLink` adds the release rule of the channel's scheduler
  (:class:`~channel.scheduler.ReleaseQueue`) in simulated time: the offline
  lab's link. Live, :class:`~channel.scheduler.Scheduler` releases from the
  same queue on the monotonic clock.
"""

from __future__ import annotations

import dataclasses
import hashlib
import threading
from dataclasses import dataclass, field
from typing import Generic, TypeVar

import numpy as np

from channel.scheduler import ReleaseQueue, ReleaseStats
from tp_common.config import LinkConfig
from tp_common.model.delays import DelayModel
from tp_common.model.loss import LossModel
from tp_common.wire import OPERATOR, REMOTE, LinkCounters

T = TypeVar("T")

#: Release priority of each topic: commands first, so bulk data never delays them.
TOPIC_PRIORITY = {"cmd_vel": 0, "estop": 0, "pose": 1, "odom": 1, "camera": 5}
#: Topics at or above this priority are bulk data, subject to the bandwidth cap.
BULK_PRIORITY = 5
#: Priority of topics not listed above.
DEFAULT_PRIORITY = 3
#: The two directions: name, source site, destination site.
DIRECTIONS = (("downlink", REMOTE, OPERATOR), ("uplink", OPERATOR, REMOTE))


def priority_of(topic: str) -> int:
    """The release priority of a topic (``pose``, ``camera/rgb``, ...):
    :data:`TOPIC_PRIORITY` of its first segment."""
    return TOPIC_PRIORITY.get(topic.split("/")[0], DEFAULT_PRIORITY)


@dataclass
class LinkStats:
    """Counters of one direction."""

    received: int = 0
    lost: int = 0
    duplicated: int = 0
    release: ReleaseStats = field(default_factory=ReleaseStats)

    def counters(self) -> LinkCounters:
        """Counters and release-error figures over the whole run (errors in µs)."""
        p50, p99 = self.release.percentiles_s((50.0, 99.0))
        return LinkCounters(
            received=self.received,
            forwarded=self.release.released,
            lost=self.lost,
            duplicated=self.duplicated,
            late=self.release.late,
            release_error_p50_us=p50 * 1e6,
            release_error_p99_us=p99 * 1e6,
            release_error_max_us=self.release.max_error_s * 1e6,
        )

    def summary(self) -> dict[str, float | int]:
        """:meth:`counters` as a map, for the console."""
        return dataclasses.asdict(self.counters())


def link_rngs(seed: int, robot_id: str) -> dict[str, np.random.Generator]:
    """The generators of a robot's two directions, from the channel's seed and the
    robot's id only (a stable hash of it, not Python's salted ``hash``)."""
    robot_key = int.from_bytes(hashlib.sha256(robot_id.encode()).digest()[:8], "little")
    seeds = np.random.SeedSequence(seed, spawn_key=(robot_key,)).spawn(len(DIRECTIONS))
    names = [name for name, _, _ in DIRECTIONS]
    return {name: np.random.default_rng(s) for name, s in zip(names, seeds, strict=True)}


class Impairer:
    """The per-message decisions of one direction: pure, seeded, thread-safe.

    Parameters
    ----------
    cfg : the direction's configuration.
    rng : its generator (from the configured seed).
    delay, loss : models built already, in place of ``cfg``'s (the lab's own
        instances); :meth:`reconfigure` builds ``cfg``'s again.
    """

    def __init__(
        self,
        cfg: LinkConfig,
        rng: np.random.Generator,
        *,
        delay: DelayModel | None = None,
        loss: LossModel | None = None,
    ) -> None:
        self._rng = rng
        self.stats = LinkStats()
        # Models, FIFO and bandwidth state, rng and counters share one lock:
        # Zenoh may call from several threads, and the queryable swaps models.
        self._lock = threading.Lock()
        self._apply(cfg, delay, loss)

    def _apply(
        self, cfg: LinkConfig, delay: DelayModel | None = None, loss: LossModel | None = None
    ) -> None:
        self.cfg = cfg
        self._delay: DelayModel = cfg.delay.build() if delay is None else delay
        self._loss: LossModel = cfg.loss.build() if loss is None else loss
        self._fifo_last: dict[str, float] = {}
        self._bw_free_s = -np.inf

    def reconfigure(self, cfg: LinkConfig) -> None:
        """Replace the models; messages already scheduled keep their release times."""
        with self._lock:
            self._apply(cfg)

    def admit(self, now_s: float, topic: str, size_bytes: int, priority: int) -> list[float]:
        """Release times (monotonic s) of the copies of a message received at
        ``now_s`` on ``topic``: none if lost, two if duplicated."""
        with self._lock:
            self.stats.received += 1
            if self._loss.lost(self._rng):
                self.stats.lost += 1
                return []
            cfg = self.cfg
            copies = 1
            if cfg.duplicate_prob > 0.0 and self._rng.random() < cfg.duplicate_prob:
                copies = 2
                self.stats.duplicated += 1
            targets = []
            for _ in range(copies):
                start = now_s
                if cfg.bandwidth_bytes_per_s > 0.0 and priority >= BULK_PRIORITY:
                    start = max(now_s, self._bw_free_s) + size_bytes / cfg.bandwidth_bytes_per_s
                    self._bw_free_s = start
                target = start + self._delay.sample(self._rng)
                if not cfg.reorder:
                    target = max(target, self._fifo_last.get(topic, -np.inf))
                    self._fifo_last[topic] = target
                targets.append(target)
            return targets


class SimulatedLink(Generic[T]):
    """One direction in simulated time: the :class:`Impairer`'s decisions and the
    scheduler's release rule, driven by the caller's clock.

    Call :meth:`send` and :meth:`release` with non-decreasing times. A copy is
    released exactly at its target (the live channel's release error is zero
    here).

    Parameters
    ----------
    impairer : the direction's decisions (its configuration and generator).
    """

    def __init__(self, impairer: Impairer) -> None:
        self.impairer = impairer
        self._queue: ReleaseQueue[T] = ReleaseQueue()

    def send(self, now_s: float, topic: str, size_bytes: int, item: T) -> list[float]:
        """Admit ``item`` (a message of ``size_bytes`` on ``topic``) sent at
        ``now_s`` (s); the targets of its copies (none if lost)."""
        priority = priority_of(topic)
        targets = self.impairer.admit(now_s, topic, size_bytes, priority)
        for target in targets:
            self._queue.push(target, priority, item)
        return targets

    def release(self, until_s: float) -> list[tuple[float, T]]:
        """Every copy due by ``until_s`` (s), in the order the channel releases
        them: ``(delivery time (s), item)`` pairs."""
        due = self._queue.pop_due(until_s)
        record = self.impairer.stats.release.record
        for _ in due:
            record(0.0)
        return due

    @property
    def in_flight(self) -> int:
        """Copies admitted and not yet released."""
        return len(self._queue)


__all__ = [
    "BULK_PRIORITY",
    "DEFAULT_PRIORITY",
    "DIRECTIONS",
    "TOPIC_PRIORITY",
    "Impairer",
    "LinkStats",
    "SimulatedLink",
    "link_rngs",
    "priority_of",
]
