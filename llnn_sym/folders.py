"""Atomic folder writes: a reader sees the old complete folder or the new complete one.

:func:`replacing_folder` hands the writer an empty sibling folder ``.NAME.llnn-PID-XXXX.new``;
when the writer finishes without an exception, that folder takes the place of ``NAME``
in one step (Linux ``renameat2(RENAME_EXCHANGE)``; elsewhere two renames, between which
``NAME`` is briefly absent, never partial). Entries of the old folder the writer does not
own (a user's notes, plots) move into the new one; the rest of the old folder is deleted.
On an exception nothing changes. Leftovers of a writer killed midway (siblings
``.NAME.llnn-PID-*`` of a process that no longer runs) are removed by the next writer.
"""
from __future__ import annotations

import contextlib
import ctypes
import os
import shutil
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

from .errors import UserError

_AT_FDCWD, _RENAME_EXCHANGE = -100, 2


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _remove_leftovers(path: Path) -> None:
    """Delete the temporary siblings of ``path`` whose writing process has ended."""
    for sibling in path.parent.glob(f".{path.name}.llnn-*"):
        pid = sibling.name[len(path.name) + 7:].split("-", 1)[0]
        if pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(sibling, ignore_errors=True)


def _exchange(a: Path, b: Path) -> bool:
    """Swap two existing paths in one step; False where the system cannot."""
    renameat2 = getattr(ctypes.CDLL(None, use_errno=True), "renameat2", None)
    if renameat2 is None:
        return False
    return renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0


def _fsync_tree(root: Path) -> None:
    """Flush every file and folder under ``root`` to disk."""
    for folder, _, files in os.walk(root):
        for name in [*files, "."]:
            fd = os.open(os.path.join(folder, name), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)


def check_writable_folder(path: str | Path, what: str = "folder") -> Path:
    """``path`` as a Path, checked not to be an existing file.

    Raises
    ------
    UserError
        If ``path`` exists and is not a folder.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UserError(f"{path} is an existing file; expected a {what} to write (or a new name)")
    return path


@contextlib.contextmanager
def replacing_folder(path: str | Path, owned: Callable[[str], bool], what: str = "folder") -> Iterator[Path]:
    """Write a folder atomically: yields an empty temporary folder that replaces ``path`` on success.

    Parameters
    ----------
    path : str or Path
        The folder to create or replace; its parent is created if needed.
    owned : callable, name -> bool
        True for the top-level entries the writer manages; the old folder's other
        entries are kept (moved into the new folder).
    what : str
        What the folder is, for the error messages ("run folder", "ROM folder").

    Raises
    ------
    UserError
        If ``path`` is an existing file, or writing failed (disk full, permissions, ...):
        then the old folder is unchanged.
    """
    path = check_writable_folder(path, what).absolute()
    path.parent.mkdir(parents=True, exist_ok=True)
    _remove_leftovers(path)
    stem = path.parent / f".{path.name}.llnn-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    new, old = Path(f"{stem}.new"), Path(f"{stem}.old")
    try:
        new.mkdir()
        try:
            yield new
            _fsync_tree(new)
        except OSError as exc:
            raise UserError(f"cannot write the {what} {path}: {exc.strerror or exc}; "
                            f"the {what} there is unchanged") from None
        if not path.exists():
            os.rename(new, path)
            return
        if _exchange(new, path):
            os.rename(new, old)  # ``new`` now names the old folder
        else:
            os.rename(path, old)
            os.rename(new, path)
        for entry in old.iterdir():
            if not owned(entry.name) and not (path / entry.name).exists():
                os.rename(entry, path / entry.name)
    finally:
        shutil.rmtree(new, ignore_errors=True)
        shutil.rmtree(old, ignore_errors=True)
