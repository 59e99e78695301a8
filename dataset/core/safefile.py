"""Open a file from a user-given folder only after checking what it is: type, place and size.

Importers read files named by whoever filled the folder. `open()` on a FIFO blocks until a writer
comes (forever), on `/dev/zero` or a 3 GB sparse file it reads until memory or patience runs out,
and a symbolic link may point anywhere on the machine. So nothing here is opened before `lstat`
says it is a regular file (or a link to one) whose real path lies inside the given root and whose
size is within the caller's limit. The open itself uses `O_NONBLOCK | O_NOFOLLOW` on the resolved
path (a FIFO swapped in after the check cannot block the open, a link swapped in makes it fail)
and `fstat` re-checks the opened file is the one that was checked (time-of-check/time-of-use).

Every refusal is a `FileRefused` naming the path and why; nothing of the file is echoed.
"""
from __future__ import annotations

import hashlib
import os
import stat
from pathlib import Path
from typing import BinaryIO

_KINDS = ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
          (stat.S_ISSOCK, "a socket"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"))


class FileRefused(ValueError):
    """A file that is not read: ``str()`` is ``"<path>: <reason>"``."""

    def __init__(self, path: Path | str, reason: str):
        super().__init__(f"{path}: {reason}")
        self.path = Path(path)
        self.reason = reason


def kind_of(mode: int) -> str:
    """'a FIFO (named pipe)', 'a socket', ... for a non-regular file's mode."""
    return next((name for test, name in _KINDS if test(mode)), "not a regular file")


def _size_text(n: int) -> str:
    return f"{n:,} bytes ({n / 2**20:.1f} MiB)"


def _given(path: Path | str, root: Path | str) -> Path:
    """The path as given: absolute; already spelled from ``root`` (``../amt/a.csv`` under the
    root ``../amt``, as a folder listing yields); else a name relative to ``root``."""
    p = Path(path)
    if p.is_absolute() or (not Path(root).is_absolute() and p.is_relative_to(root)):
        return p
    return Path(root) / p


def check_file(path: Path | str, root: Path | str,
               max_bytes: int | None = None) -> tuple[Path, os.stat_result]:
    """(real path, stat) of a regular file inside ``root``, or ``FileRefused``; reads nothing.

    ``path`` may be relative to ``root``. Symbolic links are followed only to a target inside
    ``root``; the size limit is checked on the stat, before any byte is read.
    """
    root_real = Path(os.path.realpath(root))
    given = _given(path, root)
    try:
        st = os.lstat(given)
    except FileNotFoundError:
        raise FileRefused(given, "file does not exist") from None
    except OSError as exc:
        raise FileRefused(given, f"cannot be examined ({exc.strerror})") from None
    link = stat.S_ISLNK(st.st_mode)
    real = Path(os.path.realpath(given))
    if not real.is_relative_to(root_real):
        what = "is a symbolic link that resolves" if link else "resolves"
        raise FileRefused(given, f"{what} to {real}, outside the import root {root_real}; "
                                 "not followed")
    if link:
        try:
            st = os.stat(real)
        except OSError:
            raise FileRefused(given, "broken symbolic link") from None
    if not stat.S_ISREG(st.st_mode):
        raise FileRefused(given, f"is {kind_of(st.st_mode)}, not a regular file; not read")
    if max_bytes is not None and st.st_size > max_bytes:
        raise FileRefused(given, f"file is {_size_text(st.st_size)}, over the limit of "
                                 f"{max_bytes:,} bytes; not read")
    return real, st


def open_checked(path: Path | str, root: Path | str,
                 max_bytes: int | None = None) -> tuple[BinaryIO, os.stat_result]:
    """``check_file``, then open without following links or blocking, and re-check the open file.

    Returns a binary file object (the caller closes it) and the opened file's ``fstat``.
    """
    real, st = check_file(path, root, max_bytes)
    given = _given(path, root)
    flags = os.O_RDONLY | os.O_NONBLOCK | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(real, flags)
    except OSError as exc:
        raise FileRefused(given, f"cannot be opened ({exc.strerror}); it changed after "
                                 "it was checked") from None
    try:
        fst = os.fstat(fd)
        if not stat.S_ISREG(fst.st_mode) or (fst.st_dev, fst.st_ino) != (st.st_dev, st.st_ino):
            raise FileRefused(given, "was replaced between its check and its opening; not read")
        if max_bytes is not None and fst.st_size > max_bytes:
            raise FileRefused(given, f"file is {_size_text(fst.st_size)}, over the limit of "
                                     f"{max_bytes:,} bytes; not read")
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb"), fst
    except BaseException:
        os.close(fd)
        raise


def read_checked(path: Path | str, root: Path | str, max_bytes: int) -> bytes:
    """The bytes of a checked file; at most ``max_bytes`` even if it grows while read."""
    f, _ = open_checked(path, root, max_bytes)
    with f:
        data = f.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise FileRefused(path, f"file grew past the limit of {max_bytes:,} bytes while "
                                "being read; not used")
    return data


def sha256_checked(path: Path | str, root: Path | str, max_bytes: int,
                   chunk: int = 1 << 20) -> str:
    """SHA-256 of a checked file, reading no more than ``max_bytes + 1`` bytes."""
    f, _ = open_checked(path, root, max_bytes)
    h, seen = hashlib.sha256(), 0
    with f:
        while seen <= max_bytes and (block := f.read(min(chunk, max_bytes + 1 - seen))):
            h.update(block)
            seen += len(block)
    if seen > max_bytes:
        raise FileRefused(path, f"file grew past the limit of {max_bytes:,} bytes while "
                                "being read; not used")
    return h.hexdigest()
