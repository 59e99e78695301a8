"""Shared command-line plumbing: the --store and executor options, and printing result rows.

Only the standard library and the store are imported here: every command's start-up pays for
this module, and `python -m dataset sql` should cost little more than DuckDB itself.
"""
from __future__ import annotations

import argparse
import csv
import datetime as dt
import decimal
import json
import math
import sys
from typing import TYPE_CHECKING, Any, Sequence

from dataset.store import STORE_ENV, Store, default_store_path

if TYPE_CHECKING:
    import pandas as pd

FORMATS = ("table", "csv", "json")


def add_store_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--store", default=None,
                        help=f"store folder (default: ${STORE_ENV} or ./store; now "
                             f"{default_store_path()})")


def open_store(args: argparse.Namespace) -> Store:
    return Store(args.store) if args.store else Store()


def add_executor_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--executor", choices=["local", "ray"], default="local",
                        help="local process pool (default) or Ray")
    parser.add_argument("--workers", type=int, default=None, help="worker processes / Ray CPUs")
    parser.add_argument("--ray-address", default=None, help="Ray cluster address (ray://…)")


def _plain(value: Any) -> Any:
    """A JSON-ready value: dates as ISO strings, decimals as floats, NaN as null."""
    if isinstance(value, (dt.datetime, dt.date, dt.time)):
        return value.isoformat()
    if isinstance(value, decimal.Decimal):
        return float(value)
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, (bytes, bytearray, memoryview)):
        return bytes(value).hex()
    if hasattr(value, "item"):  # numpy scalars
        return _plain(value.item())
    return value


def _cell(value: Any, floatfmt: str) -> str:
    if value is None:
        return "NULL"
    if isinstance(value, float):
        return "NaN" if math.isnan(value) else floatfmt.format(value)
    text = str(value)
    return text if len(text) <= 80 else text[:77] + "..."


def print_rows(columns: Sequence[str], rows: Sequence[Sequence[Any]], fmt: str = "table",
               floatfmt: str = "{:.4f}", out=None) -> None:
    """Print query results as an aligned table, CSV or a JSON list of records."""
    out = out or sys.stdout
    if fmt == "csv":
        w = csv.writer(out, lineterminator="\n")
        w.writerow(columns)
        w.writerows([["" if v is None else _plain(v) for v in r] for r in rows])
    elif fmt == "json":
        print(json.dumps([{c: _plain(v) for c, v in zip(columns, r)} for r in rows], indent=2,
                         default=str), file=out)
    elif not rows:
        print("(no rows)", file=out)
    else:
        cells = [[_cell(_plain(v), floatfmt) for v in r] for r in rows]
        numeric = [all(isinstance(_plain(r[i]), (int, float)) or r[i] is None for r in rows)
                   for i in range(len(columns))]
        widths = [max(len(str(c)), *(len(r[i]) for r in cells)) for i, c in enumerate(columns)]
        def line(values):
            return "  ".join(v.rjust(w) if num else v.ljust(w)
                             for v, w, num in zip(values, widths, numeric)).rstrip()
        print(line([str(c) for c in columns]), file=out)
        for r in cells:
            print(line(r), file=out)


def print_table(df: "pd.DataFrame", fmt: str = "table", floatfmt: str = "{:.4f}") -> None:
    """`print_rows` for a DataFrame (commands that computed one anyway)."""
    print_rows([str(c) for c in df.columns], list(df.itertuples(index=False, name=None)), fmt,
               floatfmt)
