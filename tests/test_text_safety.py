"""dataset.core.text: stored text made safe to print and to export (issue 26, point 7)."""
from dataset.core.text import spreadsheet_safe, terminal_safe


def test_terminal_safe_shows_escape_sequences_instead_of_running_them():
    assert terminal_safe("car\x1b[2J\x1b]0;owned\x07") == "car\\x1b[2J\\x1b]0;owned\\x07"
    assert terminal_safe("a\x9bb") == "a\\x9bb"          # C1 CSI
    assert terminal_safe("two\tcols\nrows é") == "two\tcols\nrows é"


def test_spreadsheet_safe_neutralises_formula_leading_cells_only():
    for bad in ("=HYPERLINK(\"http://x\")", "+cmd|' /C calc'!A0", "-2+3", "@SUM(A1)", "=1+1", "\t=1"):
        assert spreadsheet_safe(bad) == "'" + bad
    assert spreadsheet_safe("a = b") == "a = b"
    assert spreadsheet_safe(-3) == -3 and spreadsheet_safe(2.5) == 2.5 and spreadsheet_safe(None) is None
