"""Shared memory trusted only when it is private to this process's user.

A shared-memory file (a run's ring, a ``shm://`` link to a card) owned by another user, or
writable by group or others, would let someone else write the loop's commands or its log: it is
refused at open (:func:`open_private`), with the reason in one line (:func:`not_private`).
"""

from __future__ import annotations

import os
import stat
from pathlib import Path


def _user(uid: int) -> str:
    import pwd

    try:
        return f"{pwd.getpwuid(uid).pw_name} (uid {uid})"
    except KeyError:
        return f"uid {uid}"


def not_private(path: str | Path, status: os.stat_result, folder: bool = False) -> str | None:
    """Why the shared-memory file (or ``folder``) ``path`` of ``status`` (``fstat`` of the
    open file, ``lstat`` of a folder) cannot be trusted by this process, in one line; None if
    it can. A file must be a regular file of this process's user, writable by no one else; a
    folder this user's or root's, not a symlink, and writable by no one else unless sticky (as
    /dev/shm is: there no one can remove or replace another's file)."""
    me, mode = os.geteuid(), stat.S_IMODE(status.st_mode)
    if folder:
        kind_ok = stat.S_ISDIR(status.st_mode)
        owner_ok = status.st_uid in (me, 0)
        mode_ok = not mode & 0o022 or bool(mode & stat.S_ISVTX)
    else:
        kind_ok = stat.S_ISREG(status.st_mode)
        owner_ok = status.st_uid == me
        mode_ok = not mode & 0o022
    if kind_ok and owner_ok and mode_ok:
        return None
    what = ("" if kind_ok else "not a folder, " if folder else "not a regular file, ")
    return (f"{path}: {what}owned by {_user(status.st_uid)} with mode {mode:04o}; shared memory "
            f"is trusted only when it is this run's user's ({_user(me)}) and no one else may "
            "write it")


def open_private(path: str | Path, error: type[Exception]) -> int:
    """``os.open`` read-write of the shared-memory file ``path``, no symlink followed, checked
    by :func:`not_private` (the file, then its folder); raises ``error`` with the reason."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDWR | os.O_NOFOLLOW | os.O_CLOEXEC)
    except OSError as exc:
        raise error(f"{path}: {exc.strerror}") from None
    try:
        problem = not_private(path, os.fstat(fd)) or not_private(
            path.parent, os.lstat(path.parent), folder=True)
    except OSError as exc:
        os.close(fd)
        raise error(f"{path}: {exc.strerror}") from None
    if problem is not None:
        os.close(fd)
        raise error(problem)
    return fd
