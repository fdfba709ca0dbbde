"""The names a run's configuration gives the operator's extension points,
checked against the operator's registries.

The loader (:mod:`tp_common.config`, on the shared floor) cannot know the
operator's estimators, command sources and display modes without importing
this room, so it checks only their shape (strings); the operator checks the
names here at its start, before anything runs, and refuses a bad one with one
line naming the key (exit 2). The lab checks its scenarios the same way.
"""

from __future__ import annotations

from operator_site.estimators import check_estimator_names
from operator_site.shown import check_display
from operator_site.sources import check_source
from tp_common.config import RunConfig


def check_names(cfg: RunConfig) -> None:
    """Check ``[estimator] run``, ``[operator] source`` and ``[operator.task]
    display`` against the registries.

    Raises
    ------
    ConfigError
        Naming the key, the value and the names known.
    """
    check_estimator_names(cfg.estimator.run)
    check_source(cfg.operator)
    check_display(cfg.operator.task.display)


__all__ = ["check_names"]
