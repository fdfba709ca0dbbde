"""Reading the files a configuration names, bounded (tp_common/files.py): a regular
file of at most the bound, or one line saying why not; nothing blocks."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from tp_common.files import FileError, check_writable_dir, read_bytes, read_text


def test_a_regular_file_within_the_bound_is_read_whole(tmp_path: Path) -> None:
    f = tmp_path / "f"
    f.write_bytes(b"x" * 100)
    assert read_bytes(f, 100) == b"x" * 100
    with pytest.raises(FileError, match="larger than 99 bytes"):
        read_bytes(f, 99)


@pytest.mark.parametrize(
    ("make", "reason"),
    [
        (lambda p: p.mkdir(), "is a directory"),
        (lambda p: os.mkfifo(p), "not a regular file"),  # opening it must not wait for a writer
        (lambda p: p.symlink_to(p), "Too many levels of symbolic links"),
        (lambda p: None, "No such file or directory"),
    ],
)
def test_what_is_not_a_regular_file_is_refused_at_once(
    tmp_path: Path, make: object, reason: str
) -> None:
    path = tmp_path / "x"
    make(path)  # type: ignore[operator]
    with pytest.raises(FileError, match=reason) as info:
        read_bytes(path, 1 << 20)
    assert "\n" not in info.value.reason


def test_an_endless_device_is_not_read() -> None:
    with pytest.raises(FileError, match="not a regular file"):
        read_bytes("/dev/zero", 1 << 20)


def test_a_file_that_says_it_is_empty_is_still_bounded() -> None:
    """/proc's files say they are empty and are not: the bound holds on what is read."""
    with pytest.raises(FileError, match="larger than 16 bytes"):
        read_bytes("/proc/self/status", 16)


def test_text_must_be_utf8(tmp_path: Path) -> None:
    f = tmp_path / "f"
    f.write_bytes("délai".encode("latin-1"))
    with pytest.raises(FileError, match=r"not UTF-8 text \(byte 1\)"):
        read_text(f, 100)
    f.write_text("délai", encoding="utf-8")
    assert read_text(f, 100) == "délai"


def test_a_writable_folder_is_checked_without_making_it(tmp_path: Path) -> None:
    check_writable_dir(tmp_path / "a" / "b" / "c")
    check_writable_dir(tmp_path)
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "file").write_text("x")
    with pytest.raises(FileError, match="Not a directory"):
        check_writable_dir(tmp_path / "file" / "runs")
    with pytest.raises(FileError, match="is not a folder"):
        check_writable_dir(tmp_path / "file")
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    with pytest.raises(FileError, match="symbolic link to nothing"):
        check_writable_dir(tmp_path / "dangling")
    with pytest.raises(FileError, match="cannot write in /proc"):
        check_writable_dir("/proc/tp-no-such-folder")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dangling", "file"]
