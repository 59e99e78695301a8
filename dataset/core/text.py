r"""Text that enters and leaves the store: the id and text policy, and safe printing and export.

Ids and descriptions come from crowd workers and from file names, so they may hold ANSI escape
sequences (which recolour, retitle or clear a terminal) or begin with `=`, `+`, `-`, `@` (which a
spreadsheet runs as a formula when it opens a CSV export: "CSV injection"). Whatever prints or
exports a stored value passes it through here; what is stored is never changed.

What may be stored is decided here too, once for every importer (import-amt, import-meshes):

* **Object ids** use a bounded alphabet: ASCII letters, digits, `.`, `_`, `-`; 1-128 characters;
  no leading `.` (so never `.`, `..` or a hidden name). Ids come from CSV cells and file names,
  and end up in paths, SQL, URLs and terminals, where `/`, `..`, tabs, NUL, spaces or 10 kB of
  text do harm. A mesh found in a sub-folder keeps the folder in its id (`nested/plane`): each
  `/`-separated part obeys the same rule, and the whole stays within 128 characters. Ids that
  break the rule are refused (with the reason), never rewritten: a rewritten id could silently
  meet another object's.
* **Descriptions** are Unicode NFC-normalized; format characters (Unicode category Cf: zero-width
  space and joiners, byte-order marks, bidirectional overrides, soft hyphens) are removed; NUL and
  other control characters (all but tab and newline; a CR is stored as a newline) are refused;
  surrounding white space is dropped; what is left must hold a visible character and be at most
  `MAX_TEXT_CHARS` long.
* **Ratings** are ASCII digits only: `3`, not Arabic-Indic `٣`, full-width `３`, Devanagari `३`,
  or a `3` behind a no-break space (Python's `int()` and `\d` accept all of those).
"""
from __future__ import annotations

import re
import unicodedata

# C0 controls but tab and newline, DEL, the C1 controls (U+0080-U+009F, where CSI and OSC live),
# and the bidirectional controls (U+061C, U+200E/F, U+202A-U+202E, U+2066-U+2069): a right-to-left
# override (U+202E) makes a terminal or a spreadsheet show the text after it reversed, so a
# value could pass for another ("Trojan Source", CVE-2021-42574).
_CONTROL = re.compile("[\x00-\x08\x0b-\x1f\x7f-\x9f\u061c\u200e\u200f\u202a-\u202e\u2066-\u2069]")
# What also breaks one value out of its line: tab, newline, CR (already above), the Unicode line
# and paragraph separators.
_LINE_BREAKING = re.compile("[\t\n\u2028\u2029]")
# Leading characters that spreadsheet programs read as the start of a formula (OWASP's list).
FORMULA_LEADS = ("=", "+", "-", "@", "\t", "\r")


def _escaped(m: re.Match) -> str:
    return m.group().encode("unicode_escape").decode("ascii")


def terminal_safe(text: str) -> str:
    """`text` with every control character shown as a visible escape (ESC -> `\\x1b`, U+202E
    -> `\\u202e`); tab and newline are kept (multi-line messages)."""
    return _CONTROL.sub(_escaped, text)


def one_line_safe(text: str) -> str:
    """`terminal_safe`, and tab, newline and the Unicode line separators shown as escapes too
    (`\\t`, `\\n`): one value of a printed table stays on its line and in its column, so a
    stored value cannot draw rows of its own (issue 37.17)."""
    return _LINE_BREAKING.sub(_escaped, terminal_safe(text))


def spreadsheet_safe(cell: object) -> object:
    """A CSV cell that a spreadsheet shows as text: a formula-leading string gets a `'` before it.

    Numbers stay numbers (a negative number is not a formula); only strings are changed.
    """
    if isinstance(cell, str) and cell.startswith(FORMULA_LEADS):
        return "'" + cell
    return cell


ID_MAX_CHARS = 128
MAX_TEXT_CHARS = 4000  # the released descriptions reach 1,701 characters
_ID_PART = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9._-]*", re.ASCII)
_ASCII_INT = re.compile(r"[+-]?[0-9]+", re.ASCII)
_FORBIDDEN_CONTROL = re.compile(r"[\x00-\x08\x0b\x0c\x0e-\x1f\x7f-\x9f]")


def _shown(text: str, limit: int = 40) -> str:
    short = text if len(text) <= limit else text[:limit] + "…"
    return repr(terminal_safe(short))


def id_problem(object_id: str, *, folders: bool = False) -> str | None:
    """Why ``object_id`` breaks the id policy, or None when it is fine.

    ``folders=True`` (mesh ids made from a path under the import root) allows `/` between parts.
    """
    if not object_id:
        return "empty object_id"
    if len(object_id) > ID_MAX_CHARS:
        return (f"object id is {len(object_id):,} characters long, over the limit of "
                f"{ID_MAX_CHARS} ({_shown(object_id)})")
    parts = object_id.split("/") if folders else [object_id]
    for part in parts:
        if part.startswith("."):
            return f"object id {_shown(object_id)} has a part starting with '.'; ids may not"
        if not _ID_PART.fullmatch(part):
            bad = next((c for c in part if not (c.isascii() and (c.isalnum() or c in "._-"))),
                       "/" if "/" in part else "")
            allowed = "ASCII letters, digits, '.', '_', '-'" + (", and '/' between folders"
                                                                if folders else "")
            what = f"character {bad!r} (U+{ord(bad):04X})" if bad else "an empty part"
            return f"object id {_shown(object_id)} has {what}; ids may hold only {allowed}"
    return None


def clean_text(text: str) -> tuple[str | None, str | None]:
    """(normalized text, None), or (None, reason) when the text breaks the text policy."""
    bad = _FORBIDDEN_CONTROL.search(text)
    if bad:
        code = ord(bad.group())
        return None, (f"contains the control character U+{code:04X} at position "
                      f"{bad.start() + 1}; descriptions may not hold control characters")
    text = text.replace("\r\n", "\n").replace("\r", "\n")
    text = "".join(c for c in unicodedata.normalize("NFC", text)
                   if unicodedata.category(c) != "Cf").strip()
    if not text:
        return None, ("empty description (nothing visible once zero-width characters and white "
                      "space are removed)")
    if len(text) > MAX_TEXT_CHARS:
        return None, (f"description is {len(text):,} characters long, over the limit of "
                      f"{MAX_TEXT_CHARS:,}")
    return text, None


def parse_ascii_int(raw: str) -> int | None:
    """An integer written in ASCII digits (optional sign, spaces or tabs around), else None."""
    raw = raw.strip(" \t")
    return int(raw) if _ASCII_INT.fullmatch(raw) else None
