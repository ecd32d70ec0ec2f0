"""Choosing where a new sweep file goes."""

from __future__ import annotations

import datetime as _dt
import os
from pathlib import Path

from mpitof.errors import StorageError

#: Highest auto-increment number tried before giving up.
MAX_AUTO_NUMBER = 99_999


def prepare_directory(directory: Path) -> Path:
    """Create ``directory`` if needed and check that it is writable.

    Raises
    ------
    StorageError
        If it cannot be created or written to.
    """
    directory = Path(directory)
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise StorageError(f"cannot create output directory {directory}: {exc.strerror}") from None
    if not directory.is_dir():
        raise StorageError(f"output directory {directory} is not a directory")
    if not os.access(directory, os.W_OK | os.X_OK):
        read_only = bool(os.statvfs(directory).f_flag & os.ST_RDONLY)
        why = "is on a read-only file system" if read_only else "is not writable"
        raise StorageError(f"output directory {directory} {why}")
    return directory


def check_can_create(path: Path, *, needed_bytes: int = 0) -> None:
    """Check, before any long work, that a file can be created (or replaced by a
    rename) at ``path``, without creating anything.

    The nearest existing directory on the way to ``path`` must be writable and not on
    a read-only file system, and its file system must have ``needed_bytes`` free.

    Raises
    ------
    StorageError
        Naming the directory and why (read-only file system, permission denied,
        not enough space).
    """
    directory = Path(path).parent if str(Path(path).parent) else Path(".")
    while not directory.exists() and directory != directory.parent:
        directory = directory.parent
    if not directory.is_dir():
        raise StorageError(f"cannot write {path}: {directory} is not a directory")
    try:
        stat = os.statvfs(directory)
    except OSError as exc:
        raise StorageError(f"cannot write {path}: {directory}: {exc.strerror}") from None
    if stat.f_flag & os.ST_RDONLY:
        raise StorageError(
            f"cannot write {path}: {directory} is on a read-only file system; copy the file to a "
            "writable place first"
        )
    if not os.access(directory, os.W_OK | os.X_OK):
        raise StorageError(f"cannot write {path}: directory {directory} is not writable (permission denied)")
    free = (stat.f_bfree if os.geteuid() == 0 else stat.f_bavail) * stat.f_frsize
    if free < needed_bytes:
        raise StorageError(
            f"cannot write {path}: {directory} has {free / 1e6:.1f} MB free, about "
            f"{needed_bytes / 1e6:.1f} MB are needed; free some space first"
        )


def next_sweep_path(directory: Path, template: str, *, start: int = 1) -> Path:
    """Return the first path ``directory / template.format(n=..., date=...)`` that does
    not exist, counting ``n`` up from ``start``.

    The caller creates the file exclusively, so two captures racing for one name
    cannot both win; the loser asks again with a higher ``start``.
    """
    directory = prepare_directory(directory)
    date = _dt.date.today().strftime("%Y%m%d")
    for n in range(start, MAX_AUTO_NUMBER + 1):
        candidate = directory / template.format(n=n, date=date)
        if not candidate.exists():
            return candidate
        if template.format(n=n, date=date) == template.format(n=n + 1, date=date):
            break
    raise StorageError(f"no free file name for {template!r} in {directory}")


def resolve_output(
    output: str | os.PathLike | None, directory: Path, template: str
) -> tuple[Path, bool]:
    """Return ``(path, explicit)`` for ``-o PATH``, or the next auto-numbered file.

    ``-o`` naming an existing directory or ending in ``/`` means "a new
    auto-numbered file in there"; anything else is the file name itself.
    """
    if output is None:
        return next_sweep_path(directory, template), False
    out = Path(output)
    if out.is_dir() or str(output).endswith(os.sep):
        return next_sweep_path(out, template), False
    prepare_directory(out.parent if str(out.parent) else Path("."))
    from mpitof.capture.files import never_held_a_frame

    if os.path.lexists(out) and not never_held_a_frame(out):  # an empty file is replaced
        raise StorageError(
            f"{out} already exists; sweeps are never overwritten (choose another -o, "
            f"or use --resume {out} to finish an incomplete one)"
        )
    return out, True
