"""`python -m evaluation …`: evaluation reports over the store. Each command is one function."""
from __future__ import annotations

import argparse
import sys

from dataset.cli_common import add_store_argument, open_store, print_rows


def _results_table(store, name: str):
    """`results.<name>` as a DataFrame, or None when no run has published it."""
    from dataset.sql import run_sql
    folder = store.root / "tables" / "results" / name
    if not folder.is_dir() or not any(folder.glob("*.parquet")):
        return None
    return run_sql(store, f"SELECT * FROM results.{name}")


def human_baseline(args) -> int:
    """Human retrieval accuracy ± s.e. per class beside the best model's top-1 (Table II)."""
    from evaluation.human import accuracy_by_class, format_table, side_by_side
    store = open_store(args)
    where, params = [], []
    if args.snapshot:
        where.append("snapshot = ?")
        params.append(args.snapshot)
    if args.split != "any":
        where.append("split = ?")
        params.append(args.split)
    trials = store.df("SELECT class, correct FROM human_trials"
                      + (" WHERE " + " AND ".join(where) if where else ""), params)
    if trials.empty:
        print("no human-baseline trials yet (participants take them on the app's Human baseline "
              "page: `streamlit run app/Home.py`)")
        return 0
    table = side_by_side(accuracy_by_class(trials), _results_table(store, "metrics"),
                         _results_table(store, "runs"))
    cols, rows = format_table(table)
    if args.csv:
        cols = list(table.columns)
        rows = table.astype(object).where(table.notna(), None).values.tolist()
    print_rows(cols, rows, "csv" if args.csv else "table")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m evaluation", description=__doc__)
    add_store_argument(p)
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("human-baseline", help="human retrieval accuracy per class (Table II)")
    s.add_argument("--store", default=argparse.SUPPRESS, help="store folder (as before the command)")
    s.add_argument("--snapshot", default=None, help="only trials on this snapshot")
    s.add_argument("--split", default="test", help="only trials drawn from this split "
                                                   "(default test, the paper's; 'any' for all)")
    s.add_argument("--csv", action="store_true")
    s.set_defaults(func=human_baseline)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (KeyError, ValueError, FileNotFoundError, PermissionError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
