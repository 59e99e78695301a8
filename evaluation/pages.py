"""Where generated Markdown pages may be written: the rule both page writers follow.

``report --docs DIR`` (``evaluation.docs``) and ``study ... --docs DIR``
(``evaluation.studies.common.write_page``) write ``index.md`` and pages named after studies into
a folder the user names. A name is easy to get wrong (``--docs .``, ``--docs /etc``, a file), and
the folder may hold pages a person wrote (``index.md``, ``demo.md``). So, before any byte is
written (issue 37.8):

* the folder is new (missing or empty), or it is already this generator's folder: its
  ``index.md`` carries the generator's marker on its first line;
* a page about to be replaced carries the generator's marker too, and is a regular file in the
  folder (a link, FIFO or device is neither read through nor replaced);
* anything else is refused (exit 2) with the reason and the way out, and nothing is written.

Other files beside the pages (a hand-written ``history.md``, figures) are left as they are.
"""
from __future__ import annotations

import os
import stat
from pathlib import Path
from typing import Iterable

from dataset.core.errors import Refused

#: How much of a page is read to find its marker: the marker is its first line.
HEAD_BYTES = 4096


def first_line(path: Path, folder: Path) -> str | None:
    """The first line of a regular file in ``folder`` (4 KiB read at most), or None for what is
    no regular file there (a FIFO, a device, a link out of the folder, a folder)."""
    from dataset.core.safefile import FileRefused, open_checked
    try:
        f, _ = open_checked(path, folder)
    except FileRefused:
        return None
    with f:
        return f.read(HEAD_BYTES).decode("utf-8", errors="replace").split("\n")[0]


def _marked(line: str | None, markers: tuple[str, ...]) -> bool:
    return line is not None and line.startswith(markers)


def check_pages_folder(folder: Path, pages: Iterable[str], index_marker: str | tuple[str, ...],
                       page_marker: str | tuple[str, ...], option: str = "--docs") -> None:
    """Refuse (``Refused``, exit 2) writing ``pages`` (file names) into ``folder`` unless the
    module docstring's rule allows it; reads 4 KiB of each page at most, writes nothing."""
    index_markers = (index_marker,) if isinstance(index_marker, str) else index_marker
    page_markers = (page_marker,) if isinstance(page_marker, str) else page_marker
    folder = Path(folder)
    try:
        st = os.stat(folder)
    except (FileNotFoundError, NotADirectoryError):   # (a file above it: refused just below)
        _check_parent(folder, option)
        return                                   # new: created when the pages are written
    except OSError as exc:
        raise Refused(f"{option} {folder}: cannot be examined ({exc.strerror})") from None
    if not stat.S_ISDIR(st.st_mode):
        from dataset.core.safefile import kind_of
        kind = "a file" if stat.S_ISREG(st.st_mode) else kind_of(st.st_mode)
        raise Refused(f"{option} {folder}: is {kind}, not a folder; name a new folder or one "
                      f"these pages were generated into")
    try:
        empty = not any(os.scandir(folder))
    except OSError as exc:
        raise Refused(f"{option} {folder}: cannot be listed ({exc.strerror})") from None
    if empty:
        return
    index = folder / "index.md"
    if not _marked(first_line(index, folder) if _exists(index) else None, index_markers):
        raise Refused(f"{option} {folder}: this folder is not empty and holds no generated "
                      f"index.md (first line {index_markers[0][:48]}...), so it is not a folder "
                      f"these pages were generated into; nothing was written. Name a new or "
                      f"empty folder, or the results folder (e.g. docs/results)")
    foreign = [name for name in pages if name != "index.md" and _exists(folder / name)
               and not _marked(first_line(folder / name, folder), page_markers)]
    if foreign:
        raise Refused(f"{option} {folder}: {', '.join(sorted(foreign))} "
                      f"{'is' if len(foreign) == 1 else 'are'} not a generated page (no "
                      f"generator's first line, or not a regular file in the folder) and would "
                      f"be replaced; nothing was written. Move "
                      f"{'it' if len(foreign) == 1 else 'them'} away, or write to another folder")


def _exists(path: Path) -> bool:
    """Whether anything (a dangling link too) has this name."""
    return os.path.lexists(path)


def _check_parent(folder: Path, option: str) -> None:
    """A new folder must be creatable: its nearest existing ancestor is a folder."""
    parent = folder.parent
    while not _exists(parent) and parent != parent.parent:
        parent = parent.parent
    if _exists(parent) and not parent.is_dir():
        raise Refused(f"{option} {folder}: {parent} is not a folder, so {folder} cannot be "
                      f"created")
