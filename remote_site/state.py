"""What the robot keeps across a restart of its process: the e-stop latch.

A real robot's emergency stop survives a reboot of its software; this module
makes the simulated robot's do the same. Decisions made here:

* The latch is kept in one small JSON file, ``estop.json``, under the robot's
  state folder (``[remote] state_dir``; by default
  ``$XDG_STATE_HOME/telepresence/<namespace>/<robot_id>``). It is written
  atomically (a temporary file in the same folder, fsync, rename, fsync of the
  folder): a reader finds the old state or the new one, never half of either.
* It is written at start (marked not ended), whenever the latch changes (before
  the next change can be written: writers are serialised, and each writes the
  latch as it is when it writes), and at a clean end (marked ended). A clean end
  is the process stopping on its stop flag (SIGINT, SIGTERM); anything else, a
  SIGKILL, a crash, a power cut, leaves the mark unset.
* The robot **starts latched** if the file says it was latched, or that its last
  run did not end cleanly, or if the file cannot be read or understood (in
  doubt, latched). Only a missing file (a robot never run here) or a clean,
  unlatched end lets it start released.
* One process per state folder: the folder is locked (``flock``) for the
  process's life. A second robot with the same state is refused at start, since
  two drivers of one robot would each undo the other's latch.
* A folder that cannot be made, locked or written is a configuration error: a
  robot that cannot keep its latch does not run.

Which CLEAR releases a robot that starts latched is the latch's decision
(:class:`remote_site.safety.EStopLatch`, ``hold_since``): one stamped after the
start, fresh and in order, as ``docs/protocol.md`` says.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tp_common.config import ConfigError, RunConfig

log = logging.getLogger("tp-remote")

#: The latch file's name inside the state folder.
LATCH_FILE = "estop.json"
#: The lock file's name inside the state folder.
LOCK_FILE = "lock"
#: Version of the latch file's layout.
STATE_VER = 1
#: A latch file larger than this is not one of ours (bytes).
MAX_STATE_BYTES = 4096


def state_dir(cfg: RunConfig) -> Path:
    """The robot's state folder: ``[remote] state_dir``, or the default under
    ``$XDG_STATE_HOME`` (``~/.local/state`` when unset)."""
    if cfg.remote.state_dir:
        return Path(cfg.remote.state_dir).expanduser()
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "telepresence" / cfg.zenoh.namespace / cfg.zenoh.robot_id


@dataclass(frozen=True)
class Boot:
    """What the robot found at start.

    Attributes
    ----------
    latched : whether it must start latched.
    why : why it starts latched ("" if it does not).
    """

    latched: bool
    why: str


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _read(path: Path) -> Boot:
    """The boot decision from the latch file at ``path`` (module docstring)."""
    try:
        with path.open("rb") as f:
            raw = f.read(MAX_STATE_BYTES + 1)
    except FileNotFoundError:
        return Boot(False, "")
    except OSError as exc:
        return Boot(True, f"its latch file {path} cannot be read ({exc.strerror})")
    try:
        if len(raw) > MAX_STATE_BYTES:
            raise ValueError("too large")
        state: Any = json.loads(raw)
        latched, ended = state["latched"], state["ended"]
        if not isinstance(latched, bool) or not isinstance(ended, bool):
            raise ValueError("not booleans")
    except (ValueError, KeyError, TypeError):
        return Boot(True, f"its latch file {path} is not one it wrote")
    if latched:
        return Boot(True, "it was e-stopped when it last ran")
    if not ended:
        return Boot(True, "its last run did not end cleanly")
    return Boot(False, "")


class LatchStore:
    """The e-stop latch on disk, for one robot process (module docstring).

    Open it with :meth:`open` (which locks the folder and says how to start),
    report every change of the latch with :meth:`write`, and end with
    :meth:`close`; ``clean`` marks the end as a clean one.

    Parameters
    ----------
    directory : the state folder (made if missing, mode 0700).
    """

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        self.path = directory / LATCH_FILE
        self._lock_fd: int | None = None
        self._write_lock = threading.Lock()
        #: Times the latch was written.
        self.writes = 0

    def open(self) -> Boot:
        """Lock the folder, read what the last run left and mark this run as
        started (not ended). Raises ConfigError (key ``remote.state_dir``) if the
        folder cannot be used, or if another process holds it."""
        key = "remote.state_dir"
        try:
            self.directory.mkdir(mode=0o700, parents=True, exist_ok=True)
            fd = os.open(self.directory / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o600)
        except OSError as exc:
            why = f"cannot be used ({exc.strerror})"
            raise ConfigError(key, str(self.directory), why) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise ConfigError(
                key, str(self.directory), "is in use by another tp-remote of this robot"
            ) from None
        self._lock_fd = fd
        boot = _read(self.path)
        try:
            self._write_now(boot.latched, ended=False)
        except OSError as exc:
            self._unlock()
            why = f"cannot be written ({exc.strerror})"
            raise ConfigError(key, str(self.directory), why) from None
        return boot

    def write(self, latched: bool) -> None:
        """Record the latch as ``latched`` (this run not ended). A failure to
        write is logged, never raised: the latch in memory still holds."""
        try:
            self._write_now(latched, ended=False)
        except OSError as exc:
            log.error("e-stop: the latch could not be saved to %s: %s", self.path, exc.strerror)

    def close(self, latched: bool, *, clean: bool) -> None:
        """Record the end of this run (``clean``: it ended on its stop flag) with
        the latch as ``latched``, and unlock the folder."""
        if self._lock_fd is None:
            return
        try:
            self._write_now(latched, ended=clean)
        except OSError as exc:
            log.error("e-stop: the latch could not be saved to %s: %s", self.path, exc.strerror)
        self._unlock()

    def _write_now(self, latched: bool, *, ended: bool) -> None:
        state = {
            "ver": STATE_VER,
            "latched": latched,
            "ended": ended,
            "pid": os.getpid(),
            "written_ns": time.time_ns(),
        }
        data = json.dumps(state).encode()
        with self._write_lock:
            tmp = self.path.with_name(f".{LATCH_FILE}.{os.getpid()}.tmp")
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            try:
                os.write(fd, data)
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(tmp, self.path)
            _fsync_dir(self.directory)
            self.writes += 1

    def _unlock(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # closing the descriptor releases the flock
            self._lock_fd = None


__all__ = ["LATCH_FILE", "Boot", "LatchStore", "state_dir"]
