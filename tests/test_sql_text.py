"""Issue 37.17 and the SQL half of 37.18: what the console prints.

17: a value's tabs and newlines printed raw in a plain table could draw rows of its own, and a
right-to-left override (U+202E) passed raw into plain and CSV output. 18: DuckDB's "max
expression depth" error told the user to `SET max_expression_depth`, which the console refuses.
"""
from __future__ import annotations

import csv
import io
import json

import pytest

from conftest import run_cli
from dataset.core.cli import print_rows
from dataset.core.text import one_line_safe, terminal_safe
from test_sql import _filled

FAKE_ROW = ("SELECT 'car' || chr(10) || 'couch                 999' || chr(9) || 'x' AS class, "
            "'invoice' || chr(8238) || 'fdp.exe' AS file, 1 AS n")
BIDI = ["\u202e", "\u202d", "\u202a", "\u2066", "\u2067", "\u2068", "\u2069", "\u200f", "\u061c"]


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return _filled(tmp_path_factory.mktemp("text"))


def test_37_17_a_value_cannot_draw_table_rows_or_reverse_text(store):
    out = run_cli("dataset", "sql", FAKE_ROW, store=store, check=True).stdout
    lines = out.splitlines()
    assert len(lines) == 2, out  # the header and the one row: nothing the value drew
    assert "car\\ncouch                 999\\tx" in lines[1] and "\t" not in out
    assert "invoice\\u202efdp.exe" in lines[1] and "\u202e" not in out


def test_37_17_csv_and_json_show_no_bidi_control(store):
    text = run_cli("dataset", "sql", FAKE_ROW, "--csv", store=store, check=True).stdout
    assert "\u202e" not in text
    header, row = list(csv.reader(io.StringIO(text)))
    # a newline inside a quoted CSV cell is CSV, not a new row: the reader gets the value back
    assert row == ["car\ncouch                 999\tx", "invoice\\u202efdp.exe", "1"]
    text = run_cli("dataset", "sql", FAKE_ROW, "--json", store=store, check=True).stdout
    assert "\u202e" not in text and json.loads(text)[0]["file"] == "invoice\u202efdp.exe"


@pytest.mark.parametrize("char", BIDI + ["\u2028", "\u2029", "\t", "\n", "\r", "\x1b", "\x85"])
def test_37_17_every_line_or_direction_breaking_character_is_escaped(char):
    out = io.StringIO()
    print_rows([f"h{char}"], [(f"a{char}b",)], out=out)
    assert len(out.getvalue().splitlines()) == 2 and char not in out.getvalue().replace("\n", "")
    assert one_line_safe(char) == char.encode("unicode_escape").decode("ascii")
    out = io.StringIO()
    print_rows(["h"], [(f"a{char}b",)], "csv", out=out)
    if char not in "\t\n\r\u2028\u2029":  # CSV quotes those itself; the cell stays one cell
        assert char not in out.getvalue()


def test_37_17_messages_keep_their_lines_but_not_bidi():
    assert terminal_safe("line 1\nline 2\t\u202e") == "line 1\nline 2\t\\u202e"


def test_37_18_the_depth_error_says_what_works_in_this_console(store):
    deep = "SELECT " + "(" * 1200 + "1" + ")" * 1200
    proc = run_cli("dataset", "sql", deep, store=store)
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    assert "SET max_expression_depth" not in proc.stderr
    assert "nested more than 1000 levels deep" in proc.stderr and "WITH clause" in proc.stderr
    from dataset.snapshot import sql as console
    with pytest.raises(ValueError, match="console does not let you raise"):
        console.query(store, "SELECT " + " + ".join(["1"] * 3000))
    # what the message suggests works: a list function instead of the chain of operators
    assert console.query(store, "SELECT list_sum(range(1, 3001))")[1] == [(4501500,)]
