"""The robot's e-stop latch on disk (remote_site/state.py): how a robot starts
after each way its last run can have ended."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from remote_site.state import LATCH_FILE, LatchStore, state_dir
from tp_common.config import ConfigError, load_config, with_zenoh_overrides


def _run(directory: Path, *, latch: bool | None, clean: bool | None) -> None:
    """One robot run: latched (or not) during it, ending cleanly, by a crash
    (``clean=False``: the end never written), or still running (None)."""
    store = LatchStore(directory)
    store.open()
    if latch is not None:
        store.write(latch)
    if clean is True:
        store.close(bool(latch), clean=True)
    elif clean is False:
        store._unlock()  # what a SIGKILL leaves: the last write, the lock released


def test_a_robot_never_run_here_starts_released(tmp_path: Path) -> None:
    boot = LatchStore(tmp_path / "new").open()
    assert not boot.latched and boot.why == ""


def test_a_clean_unlatched_end_starts_released(tmp_path: Path) -> None:
    _run(tmp_path, latch=False, clean=True)
    assert not LatchStore(tmp_path).open().latched


@pytest.mark.parametrize(
    ("latch", "clean", "why"),
    [
        (True, True, "it was e-stopped when it last ran"),
        (True, False, "it was e-stopped when it last ran"),
        (False, False, "its last run did not end cleanly"),
        (None, False, "its last run did not end cleanly"),
    ],
)
def test_latched_or_an_unclean_end_starts_latched(
    tmp_path: Path, latch: bool | None, clean: bool, why: str
) -> None:
    _run(tmp_path, latch=latch, clean=clean)
    boot = LatchStore(tmp_path).open()
    assert boot.latched and boot.why == why


@pytest.mark.parametrize(
    "content", [b"", b"{", b"null", b'{"latched": "no", "ended": true}', b"x" * 10_000, b"\xff\xfe"]
)
def test_a_latch_file_it_cannot_understand_starts_latched(tmp_path: Path, content: bytes) -> None:
    (tmp_path / LATCH_FILE).write_bytes(content)
    boot = LatchStore(tmp_path).open()
    assert boot.latched and "not one it wrote" in boot.why


def test_the_latch_file_says_what_the_latch_is_after_every_write(tmp_path: Path) -> None:
    store = LatchStore(tmp_path)
    store.open()
    for latched in (True, False, True):
        store.write(latched)
        state = json.loads((tmp_path / LATCH_FILE).read_text())
        assert state["latched"] is latched and state["ended"] is False
    store.close(True, clean=True)
    assert json.loads((tmp_path / LATCH_FILE).read_text())["ended"] is True
    # Nothing but the latch and the lock is left (no temporary files).
    assert sorted(p.name for p in tmp_path.iterdir()) == [LATCH_FILE, "lock"]


def test_a_second_robot_on_the_same_state_is_refused(tmp_path: Path) -> None:
    first = LatchStore(tmp_path)
    first.open()
    with pytest.raises(ConfigError, match=r"remote\.state_dir.*in use by another tp-remote"):
        LatchStore(tmp_path).open()
    first.close(False, clean=True)
    assert not LatchStore(tmp_path).open().latched


def test_a_state_folder_that_is_a_file_is_a_config_error(tmp_path: Path) -> None:
    (tmp_path / "f").write_text("")
    with pytest.raises(ConfigError, match=r"remote\.state_dir.*cannot be used"):
        LatchStore(tmp_path / "f").open()


def test_the_default_state_folder_is_per_robot_under_xdg_state_home(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path))
    cfg = with_zenoh_overrides(load_config(), {"namespace": "lab", "robot_id": "beam7"})
    assert state_dir(cfg) == tmp_path / "telepresence" / "lab" / "beam7"
