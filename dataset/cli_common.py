"""Shared command-line plumbing: the --store option and printing tables."""
from __future__ import annotations

import argparse
import sys

import pandas as pd

from dataset.store import STORE_ENV, Store, default_store_path


def add_store_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--store", default=None,
                        help=f"store folder (default: ${STORE_ENV} or ./store; now "
                             f"{default_store_path()})")


def open_store(args: argparse.Namespace) -> Store:
    return Store(args.store) if args.store else Store()


def print_table(df: pd.DataFrame, fmt: str = "table", floatfmt: str = "{:.4f}") -> None:
    if fmt == "csv":
        df.to_csv(sys.stdout, index=False)
    elif fmt == "json":
        print(df.to_json(orient="records", date_format="iso", indent=2))
    elif df.empty:
        print("(no rows)")
    else:
        print(df.to_string(index=False, float_format=lambda x: floatfmt.format(x),
                           max_colwidth=80))
