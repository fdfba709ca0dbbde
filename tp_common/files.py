"""Reading the files a configuration names, bounded.

A run reads files that its configuration or its command line names: the run
configuration itself, a calibration, a task, an experiment (TOML), a trace of
delays, waypoints and a recorded trajectory (CSV). A name is input like any
other: it may be a directory, a device that never ends (``/dev/zero``), a FIFO
that blocks until someone writes, a symlink loop, gigabytes, or bytes that are
not text. :func:`read_text` is the one way such a file is read: it opens it
without blocking, takes a regular file only, reads at most a bound of bytes
(so what a file can cost in memory is known before it is parsed) and decodes
UTF-8; anything else raises :class:`FileError` with a one-line reason that
the caller puts after the key that named the file.

A folder a run will write in (the operator's ``out_dir``) is checked by
:func:`check_writable_dir` before anything starts, without making it.
"""

from __future__ import annotations

import os
import stat
import tempfile
from pathlib import Path

#: Largest configuration file read (bytes): TOML, or a Zenoh json5. The shipped
#: ``default.toml`` is 22 kB, a task or a calibration under 2 kB: 1 MiB is 40
#: times the largest, and parsed it costs some tens of MiB at most.
MAX_CONFIG_BYTES = 1 << 20
#: Largest CSV data file read (bytes): a trace of delays, waypoints or a
#: recorded trajectory. A trajectory is about 60 bytes a tick, so 16 MiB holds
#: over 9 minutes at 500 Hz (a live raster run is 40 s, 1.4 MB); parsed into
#: Python floats a file costs at most about 20 times its size (0.3 GiB).
MAX_CSV_BYTES = 16 << 20


class FileError(ValueError):
    """A named file or folder that cannot be used; ``reason`` is one line, without
    the name."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(reason)


def read_bytes(path: str | Path, max_bytes: int) -> bytes:
    """The bytes of the regular file at ``path``, at most ``max_bytes`` of them.

    Raises
    ------
    FileError
        It cannot be opened (missing, a symlink loop, no permission: the
        system's reason), is a directory or not a regular file (a device, a
        FIFO, a socket), or holds more than ``max_bytes``.
    """
    try:
        # O_NONBLOCK: opening a FIFO for reading would wait for a writer; on a
        # regular file the flag changes nothing.
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as exc:
        raise FileError(exc.strerror or "cannot be opened") from None
    try:
        st = os.fstat(fd)
        if stat.S_ISDIR(st.st_mode):
            raise FileError("is a directory, not a file")
        if not stat.S_ISREG(st.st_mode):
            raise FileError("not a regular file (a device, FIFO or socket)")
        if st.st_size > max_bytes:
            raise FileError(_too_big(max_bytes))
        # One byte more than allowed tells a file that is too big (or grew),
        # whatever its size said (a /proc file says 0).
        chunks: list[bytes] = []
        left = max_bytes + 1
        while left > 0:
            chunk = os.read(fd, min(left, 1 << 20))
            if not chunk:
                break
            chunks.append(chunk)
            left -= len(chunk)
    except OSError as exc:
        raise FileError(exc.strerror or "cannot be read") from None
    finally:
        os.close(fd)
    data = b"".join(chunks)
    if len(data) > max_bytes:
        raise FileError(_too_big(max_bytes))
    return data


def _too_big(max_bytes: int) -> str:
    if max_bytes % (1 << 20) == 0:
        return f"larger than {max_bytes >> 20} MiB"
    return f"larger than {max_bytes} bytes"


def read_text(path: str | Path, max_bytes: int) -> str:
    """The UTF-8 text of the regular file at ``path`` (:func:`read_bytes`).

    Raises
    ------
    FileError
        As :func:`read_bytes`, or the bytes are not UTF-8 text.
    """
    data = read_bytes(path, max_bytes)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise FileError(f"not UTF-8 text (byte {exc.start})") from None


def check_writable_dir(path: str | Path) -> None:
    """Check that ``path`` is a folder, or can be made one, that files can be
    written in; make nothing that stays.

    The nearest folder of ``path`` and its parents that exists is tried by
    making a folder in it and removing it again: the only test that holds for
    root, for read-only file systems and for ``/proc``.

    Raises
    ------
    FileError
        A part of ``path`` is not a folder (a file, a symlink to nothing or in
        a loop), or nothing can be made in the nearest folder that exists.
    """
    here = Path(path).absolute()
    while True:
        try:
            mode = os.stat(here).st_mode
            break
        except FileNotFoundError:
            if os.path.lexists(here):
                raise FileError(f"{here} is a symbolic link to nothing") from None
            here = here.parent
        except OSError as exc:
            raise FileError(f"{here}: {exc.strerror}") from None
    if not stat.S_ISDIR(mode):
        raise FileError(f"{here} is not a folder")
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".tp-write-check-", dir=here))
    except OSError as exc:
        raise FileError(f"cannot write in {here} ({exc.strerror})") from None


__all__ = [
    "MAX_CONFIG_BYTES",
    "MAX_CSV_BYTES",
    "FileError",
    "check_writable_dir",
    "read_bytes",
    "read_text",
]
