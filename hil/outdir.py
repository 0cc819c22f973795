"""Output folders: made (or refused with one line naming the option and the path), and locked while written.

Two runs given the same ``--out`` would write one log over the other; the
second one is refused instead (exit 2), naming the folder and the process
writing it. The lock is an ``fcntl`` lock on ``DIR/.lock``, held while the
run writes and removed afterwards; a process that dies loses its lock with
it, so a killed run never leaves the folder locked.
"""
from __future__ import annotations

import fcntl
import os
from pathlib import Path

from ddmr_errors import UserError

LOCK_NAME = ".lock"

__all__ = ["LOCK_NAME", "OutDirError", "OutDirLock", "lock_out_dir", "make_out_dir"]


class OutDirError(UserError, ValueError):
    """An output folder that cannot be made or written, or that another run is writing."""

    def __init__(self, option: str, path: str | Path, reason: str):
        super().__init__(f"{option} = {str(path)!r}: {reason}", key=option, value=str(path))


def make_out_dir(path: str | Path, option: str = "--out") -> Path:
    """``path`` as a folder, made with its parents; OutDirError (one line) when it cannot be."""
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise OutDirError(option, out, "exists and is not a folder; give a folder (or a new name)") from None
    except NotADirectoryError:
        raise OutDirError(option, out, "a part of the path is a file, not a folder") from None
    except OSError as e:
        raise OutDirError(option, out, f"cannot make the folder: {e.strerror or e}") from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise OutDirError(option, out, "cannot write in this folder: permission denied")
    return out


class OutDirLock:
    """The lock on one output folder; release() (or leaving the ``with``) frees and removes it."""

    def __init__(self, path: Path, fd: int):
        self.path, self._fd = path, fd

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            os.unlink(self.path)  # while still locked: a waiter re-checks the inode (see lock_out_dir)
        except OSError:
            pass
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> "OutDirLock":
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def lock_out_dir(path: str | Path, option: str = "--out") -> OutDirLock:
    """Make ``path`` and lock it for this process; OutDirError if another process holds it."""
    out = make_out_dir(path, option)
    lock = out / LOCK_NAME
    while True:
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as e:
            raise OutDirError(option, out, f"cannot write in this folder: {e.strerror or e}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                holder = os.read(fd, 32).decode(errors="replace").strip() or "?"
            finally:
                os.close(fd)
            raise OutDirError(option, out, f"another run (pid {holder}) is writing this folder; wait for it to "
                              "end or give another folder") from None
        try:
            same = os.stat(lock).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)  # the holder removed the file between our open and our lock: take the new one
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())
    return OutDirLock(lock, fd)
