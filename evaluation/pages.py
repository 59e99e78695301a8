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

Other files beside the pages (a hand-written ``history.md``) are left as they are. Figures
(``report --docs DIR --figures``: ``DIR/figures/<run>.png``) follow the same rule
(``check_figures``): ``figures/`` must be a folder, not a link; a PNG is replaced only when it
is a regular file this generator wrote, which its own PNG text chunk ``generated-by`` says
(``mark_png``; a name alone would not: a person may keep a hand-made ``<run>.png`` there), or,
for figures written before that chunk existed, when the generated page being replaced
references it. Anything else is refused before a byte of a page or figure is written.
"""
from __future__ import annotations

import os
import stat
import struct
import zlib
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


#: The PNG text chunk keyword that says which generator wrote a figure.
FIGURE_KEY = b"generated-by"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def mark_png(data: bytes, marker: str) -> bytes:
    """``data`` (a PNG) with a ``tEXt`` chunk ``generated-by: marker`` right after its header
    chunk, where ``figure_marker`` finds it in the file's first bytes."""
    if not data.startswith(_PNG_SIGNATURE) or data[12:16] != b"IHDR":
        raise ValueError("not a PNG: cannot mark it as generated")
    end = 8 + 12 + struct.unpack(">I", data[8:12])[0]
    body = b"tEXt" + FIGURE_KEY + b"\0" + marker.encode("latin-1", errors="replace")
    chunk = struct.pack(">I", len(body) - 4) + body + struct.pack(">I", zlib.crc32(body))
    return data[:end] + chunk + data[end:]


def figure_marker(path: Path, folder: Path) -> str | None:
    """The ``generated-by`` text of a regular PNG file in ``folder`` (read from its first 4 KiB
    without following a link), or None: no such chunk, no PNG, or no regular file there."""
    from dataset.core.safefile import FileRefused, open_checked
    try:
        f, _ = open_checked(path, folder)
    except FileRefused:
        return None
    with f:
        head = f.read(HEAD_BYTES)
    at = 8 if head.startswith(_PNG_SIGNATURE) else len(head)
    while at + 8 <= len(head):
        n, kind = struct.unpack(">I", head[at:at + 4])[0], head[at + 4:at + 8]
        if kind == b"IDAT":
            break
        if kind == b"tEXt" and head[at + 8:at + 8 + n].startswith(FIGURE_KEY + b"\0"):
            return head[at + 9 + len(FIGURE_KEY):at + 8 + n].decode("latin-1")
        at += 12 + n
    return None


def check_figures(folder: Path, names: Iterable[str], marker: str,
                  referenced: Iterable[str] = (), option: str = "--figures") -> None:
    """Refuse (``Refused``, exit 2) writing the figures ``names`` into ``folder`` (``DIR/figures``)
    unless the module docstring's rule allows it: ``folder`` is missing or a folder (no link),
    and each existing figure is a regular file marked by ``marker`` or in ``referenced`` (the
    figures the generated pages being replaced show). Writes nothing."""
    folder = Path(folder)
    try:
        st = os.lstat(folder)
    except FileNotFoundError:
        return
    if not stat.S_ISDIR(st.st_mode):
        from dataset.core.safefile import kind_of
        kind = "a link" if stat.S_ISLNK(st.st_mode) else (
            "a file" if stat.S_ISREG(st.st_mode) else kind_of(st.st_mode))
        raise Refused(f"{option}: {folder} is {kind}, not a folder of generated figures; nothing "
                      f"was written. Move it away, or generate the pages without {option}")
    referenced = set(referenced)
    foreign = []
    for name in names:
        path = folder / name
        if not _exists(path):
            continue
        mode = os.lstat(path).st_mode
        if not stat.S_ISREG(mode) or not (figure_marker(path, folder) == marker
                                           or name in referenced):
            foreign.append(name)
    if foreign:
        raise Refused(f"{option}: {', '.join(sorted(foreign))} in {folder} "
                      f"{'is' if len(foreign) == 1 else 'are'} not a figure this generator wrote "
                      f"(a link, not a regular file, or a PNG without its generated-by mark) and "
                      f"would be replaced; nothing was written. Move "
                      f"{'it' if len(foreign) == 1 else 'them'} away, or generate the pages "
                      f"without {option}")
