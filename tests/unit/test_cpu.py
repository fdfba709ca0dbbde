"""Keeping a process on one CPU (``--cpu``), as tp-launch does: the plan and the
refusals (the real processes: ``tests/process/test_cpu_process.py``)."""

from __future__ import annotations

import pytest

from tp_common import cpu

CPUS = cpu.allowed()


def test_one_cpu_is_not_pinned() -> None:
    assert cpu.plan(["channel", "remote", "operator"], [3]) == {}


def test_the_operator_keeps_to_one_cpu_and_the_channel_and_the_robot_to_another() -> None:
    names = ["channel", "remote", "operator"]
    assert cpu.plan(names, [0, 1]) == {"operator": 0, "channel": 1, "remote": 1}
    assert cpu.plan(names, [2, 5, 7]) == {"operator": 2, "channel": 7, "remote": 7}


def test_a_cpu_this_process_may_not_use_is_refused_in_one_line() -> None:
    bad = max(CPUS) + 1
    with pytest.raises(cpu.CpuError, match=rf"^--cpu {bad}: not one of this process's CPUs"):
        cpu.pin(bad)
    assert cpu.allowed() == CPUS  # nothing changed


def test_unpin_child_without_a_pinned_parent_changes_nothing(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv(cpu.ENV_BEFORE, raising=False)
    cpu.unpin_child()
    assert cpu.allowed() == CPUS
