"""`python -m annotation …`: agreement statistics over the store's ratings."""
from __future__ import annotations

import argparse
import sys

from dataset.cli_common import add_store_argument, open_store, print_table


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m annotation", description=__doc__)
    add_store_argument(p)
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("agreement", help="Krippendorff's alpha and rating statistics per attribute")
    s.add_argument("--class", dest="class_name", default=None)
    s.add_argument("--csv", action="store_true")
    args = p.parse_args(argv)
    from dataset.agreement import compute_and_store  # reads the store, computes with annotation
    try:
        table = compute_and_store(open_store(args), args.class_name)
    except KeyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if table.empty:
        print("no ratings in the store yet (import some with `python -m dataset import-amt DIR`)")
        return 0
    print_table(table, "csv" if args.csv else "table")
    return 0


if __name__ == "__main__":
    sys.exit(main())
