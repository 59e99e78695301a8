"""Text that leaves the store: made safe for the terminal and for spreadsheets.

Ids and descriptions come from crowd workers and from file names, so they may hold ANSI escape
sequences (which recolour, retitle or clear a terminal) or begin with `=`, `+`, `-`, `@` (which a
spreadsheet runs as a formula when it opens a CSV export: "CSV injection"). Whatever prints or
exports a stored value passes it through here; what is stored is never changed.
"""
from __future__ import annotations

import re

# C0 controls but tab and newline, DEL, and the C1 controls (U+0080-U+009F, where CSI and OSC live)
_CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f-\x9f]")
# Leading characters that spreadsheet programs read as the start of a formula (OWASP's list).
FORMULA_LEADS = ("=", "+", "-", "@", "\t", "\r")


def terminal_safe(text: str) -> str:
    """`text` with every control character shown as a visible escape (ESC -> `\\x1b`)."""
    return _CONTROL.sub(lambda m: m.group().encode("unicode_escape").decode("ascii"), text)


def spreadsheet_safe(cell: object) -> object:
    """A CSV cell that a spreadsheet shows as text: a formula-leading string gets a `'` before it.

    Numbers stay numbers (a negative number is not a formula); only strings are changed.
    """
    if isinstance(cell, str) and cell.startswith(FORMULA_LEADS):
        return "'" + cell
    return cell
