"""Import crowd annotations in the public AMT format of Cohen et al. (2019).

Files are `<prefix>_<split>.csv` without a header, rows
`object_id, attr_1, ..., attr_6, description`. Worker ids were not released, so each row becomes a
*response* (six ratings and one sentence) by the anonymous annotator `amt:anonymous`; the response
id is a hash of the row's content and its occurrence number, which makes re-importing the same
files a no-op. The whole import is one transaction: a failure leaves the store as it was.

Files are read defensively: a UTF-8 byte-order mark is dropped, a row with bytes that are not
UTF-8 is rejected at its line (the rest of the file is read), a quote that is opened and never
properly closed is reported at the line where it opened and reading goes on at the next line
(instead of swallowing the rest of the file into one description), exact repeats of a row are
kept (independent workers do give identical answers) but counted per file, and every entry of
the folder that is not imported is listed with the reason.
"""
from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import re
import stat
from collections import Counter
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterator

from dataset.core.safefile import FileRefused, check_file, kind_of, read_checked
from dataset.core.schema import class_for_prefix, load_schema
from dataset.core.store import Store, atomic_write_bytes
from dataset.core.text import clean_text, id_problem, parse_ascii_int, terminal_safe
from dataset.core.errors import Refused

AMT_ANNOTATOR = "amt:anonymous"
SPLIT_ORDER = ("train", "dev", "test")
FILE_RE = re.compile(r"^(?P<prefix>[A-Za-z0-9]+)_(?P<split>[A-Za-z0-9]+)\.csv$", re.IGNORECASE)
_NOT_UTF8 = re.compile("[\udc80-\udcff]")  # undecodable bytes, as surrogateescape keeps them
N_COLUMNS = 8
# The released files are at most a few MB (car_train.csv: 2.3 MB); far more is not an AMT export.
MAX_FILE_BYTES = 256 * 2**20
EXPECTED_ROWS_PER_OBJECT = 10


@dataclass
class BadRow:
    file: str
    line: int
    reason: str

    def __str__(self) -> str:
        return f"{self.file}:{self.line}: {self.reason}"


@dataclass
class ImportReport:
    files: list[str] = field(default_factory=list)
    rows_read: int = 0
    rows_valid: int = 0
    responses_new: int = 0
    objects_new: int = 0
    objects_by_class: dict[str, int] = field(default_factory=dict)
    rows_by_class: dict[str, int] = field(default_factory=dict)
    bad_rows: list[BadRow] = field(default_factory=list)
    skipped_files: list[tuple[str, str]] = field(default_factory=list)  # name, why
    duplicate_rows: dict[str, int] = field(default_factory=dict)  # file -> exact repeats kept
    duplicated_distinct: int = 0  # distinct rows that occur more than once
    odd_row_counts: list[tuple[str, str, int]] = field(default_factory=list)  # class, id, rows
    strict_refused: bool = False
    seconds: float = 0.0

    def summary(self) -> str:
        lines = [f"read {self.rows_read} rows from {len(self.files)} files in {self.seconds:.1f}s"]
        for cls in sorted(self.objects_by_class):
            lines.append(f"  {cls:<9} {self.objects_by_class[cls]:>6} objects "
                         f"{self.rows_by_class[cls]:>7} annotation rows")
        if self.strict_refused:
            lines.append(f"REFUSED (--strict): {len(self.bad_rows)} bad rows; nothing was written")
        else:
            lines.append(f"new: {self.objects_new} objects, {self.responses_new} responses "
                         f"(already present rows are skipped)")
        if self.bad_rows:
            lines.append(f"{len(self.bad_rows)} bad rows rejected:")
            lines += [f"  {b}" for b in self.bad_rows[:50]]
            if len(self.bad_rows) > 50:
                lines.append(f"  … and {len(self.bad_rows) - 50} more (see the JSON report)")
        if self.duplicate_rows:
            lines.append(f"{sum(self.duplicate_rows.values())} rows repeat an earlier row exactly "
                         f"({self.duplicated_distinct} distinct rows occur more than once; kept: "
                         f"identical answers of different workers are real responses):")
            lines += [f"  {f}: {n}" for f, n in sorted(self.duplicate_rows.items())]
        if self.skipped_files:
            lines.append(f"{len(self.skipped_files)} entries of the folder not imported:")
            lines += [f"  {f}: {why}" for f, why in self.skipped_files]
        if self.odd_row_counts:
            lines.append(f"{len(self.odd_row_counts)} objects without exactly "
                         f"{EXPECTED_ROWS_PER_OBJECT} rows (imported):")
            lines += [f"  {c} {o}: {n} rows" for c, o, n in self.odd_row_counts]
        return terminal_safe("\n".join(lines))  # ids and file names may hold ANSI escapes

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2)


class ImportRefused(Refused, RuntimeError):
    def __init__(self, report: ImportReport):
        super().__init__(report.summary())
        self.report = report


@dataclass
class _Row:
    file: str
    line: int
    cls: str
    split: str
    object_id: str
    ratings: list[int]
    text: str


def _records(path: Path, root: Path) -> Iterator[tuple[int, list[str] | None, str | None]]:
    """(line, fields, None) for each CSV record of a file, or (line, None, reason) for a bad one.

    `line` is where the record starts. A record whose quoting is broken (a quote that never
    closes, or text after a closing quote) is reported at its first line and reading starts
    over on the next line, so one stray quote costs one row, not the rest of the file.
    """
    data = read_checked(path, root, MAX_FILE_BYTES)  # type, place, size before a byte is read
    text = data.decode("utf-8", errors="surrogateescape").removeprefix("\ufeff")
    lines = list(io.StringIO(text, newline=""))  # splits at \n, \r\n and \r, as csv does
    pos = 0  # lines consumed

    def feed() -> Iterator[str]:
        nonlocal pos
        while pos < len(lines):
            pos += 1
            yield lines[pos - 1]

    reader = csv.reader(feed(), strict=True)
    while pos < len(lines):
        start = pos + 1
        try:
            fields = next(reader)
        except StopIteration:
            break
        except csv.Error as exc:
            if "unexpected end of data" in str(exc):
                reason = (f"a quote opened on this line is never closed (it would swallow the "
                          f"{len(lines) - start} lines after it into one description)")
            elif pos > start:
                reason = (f"a quote opened on this line is not closed properly ({exc}, "
                          f"on line {pos})")
            else:
                reason = f"unreadable CSV ({exc})"
            yield start, None, reason
            pos = start  # start over on the line after the broken record
            reader = csv.reader(feed(), strict=True)
            continue
        for number in range(start, pos + 1):
            bad = _NOT_UTF8.search(lines[number - 1])
            if bad:
                byte = ord(bad.group()) - 0xDC00
                yield number, None, (f"not UTF-8 (byte 0x{byte:02X} at column {bad.start() + 1}); "
                                     f"save the file as UTF-8")
                break
        else:
            yield start, fields, None


def _parse_file(path: Path, root: Path, cls: str, split: str, report: ImportReport) -> list[_Row]:
    rows = []
    for line, fields, problem in _records(path, root):
        report.rows_read += 1
        if problem:
            report.bad_rows.append(BadRow(path.name, line, problem))
            continue
        if len(fields) != N_COLUMNS:
            report.bad_rows.append(BadRow(path.name, line,
                f"expected {N_COLUMNS} columns (object_id, attr_1..attr_6, description), "
                f"got {len(fields)}"))
            continue
        object_id = fields[0].strip(" ")
        problem = id_problem(object_id)  # the id policy in dataset.core.text
        if problem:
            report.bad_rows.append(BadRow(path.name, line, problem))
            continue
        ratings, problem = [], None
        for i, raw in enumerate(fields[1:7], start=1):
            value = parse_ascii_int(raw)  # ASCII digits only: not ٣, ３, ३ or a no-break space
            if value is None:
                problem = (f"attr_{i} = {terminal_safe(repr(raw[:40]))} is not an integer "
                           f"rating 1-5 (ASCII digits)")
                break
            if not 1 <= value <= 5:
                problem = f"attr_{i} = {value} is outside the rating scale 1-5"
                break
            ratings.append(value)
        if problem:
            report.bad_rows.append(BadRow(path.name, line, problem))
            continue
        text, problem = clean_text(fields[7])
        if problem:
            report.bad_rows.append(BadRow(path.name, line, problem))
            continue
        rows.append(_Row(path.name, line, cls, split, object_id, ratings, text))
    return rows


def check_folder(directory: Path) -> None:
    """FileNotFoundError naming ``directory`` and what it is, unless it is a folder (checked
    before anything is read: a FIFO or a file named here is refused, not opened)."""
    if not directory.is_dir():
        if not os.path.lexists(directory):
            what = "does not exist"
        elif not directory.exists():
            what = "is a broken symbolic link"
        else:
            what = f"is {kind_of(os.stat(directory).st_mode)}, not a folder"
        raise FileNotFoundError(f"{directory}: {what}; import-amt takes the folder that holds "
                                f"the <prefix>_<split>.csv files")


def _collect(directory: Path, report: ImportReport) -> list[_Row]:
    check_folder(directory)
    files = []
    for p in sorted(directory.iterdir()):
        if stat.S_ISDIR(p.lstat().st_mode):  # lstat: a link is checked where it is read
            report.skipped_files.append((p.name, "a folder (import-amt does not look inside)"))
        elif p.suffix.lower() != ".csv":
            report.skipped_files.append((p.name, "not a .csv file"))
        else:
            files.append(p)
    if not files:
        raise FileNotFoundError(f"{directory}: no <prefix>_<split>.csv files found")
    schema = load_schema()
    prefixes = sorted(c.amt_file_prefix for c in schema.values())
    rows: list[_Row] = []
    # Process train before dev before test so conflicts are reported against the earlier split.
    def order(p: Path):
        m = FILE_RE.match(p.name)
        split = m["split"].lower() if m else ""
        return (SPLIT_ORDER.index(split) if split in SPLIT_ORDER else 9, p.name)
    for path in sorted(files, key=order):
        m = FILE_RE.match(path.name)
        if not m or m["split"].lower() not in SPLIT_ORDER:
            report.bad_rows.append(BadRow(path.name, 0,
                f"file name must be <prefix>_<split>.csv with split one of {SPLIT_ORDER}"))
            continue
        cls = class_for_prefix(m["prefix"].lower())
        try:
            check_file(path, directory, MAX_FILE_BYTES)
        except FileRefused as exc:  # a FIFO, socket, device or a link out of the folder
            report.bad_rows.append(BadRow(path.name, 0, exc.reason))
            continue
        report.files.append(path.name)
        if cls is None:
            records = list(_records(path, directory))
            report.rows_read += len(records)
            report.bad_rows += [BadRow(path.name, line, f"unknown class prefix {m['prefix']!r}; "
                                       f"expected one of {prefixes}") for line, _, _ in records]
            continue
        try:
            rows += _parse_file(path, directory, cls.name, m["split"].lower(), report)
        except FileRefused as exc:  # replaced between the check above and the read
            report.bad_rows.append(BadRow(path.name, 0, exc.reason))
    return rows


def _count_duplicates(rows: list[_Row], report: ImportReport) -> None:
    """Rows identical to an earlier one (object, ratings, text): kept, and counted per file."""
    seen: Counter = Counter()
    dups: Counter = Counter()
    for r in rows:
        key = (r.cls, r.object_id, *r.ratings, r.text)
        if seen[key]:
            dups[r.file] += 1
        seen[key] += 1
    report.duplicate_rows = dict(sorted(dups.items()))
    report.duplicated_distinct = sum(1 for n in seen.values() if n > 1)


def _reject_conflicts(rows: list[_Row], existing: dict[str, tuple[str, str, str]],
                      report: ImportReport) -> list[_Row]:
    """An object must keep one class and one split; later rows that disagree are rejected."""
    first: dict[str, _Row] = {}
    kept = []
    for r in rows:
        if r.object_id in existing:
            cls, split, origin = existing[r.object_id]
            if cls != r.cls or (origin == "given" and split != r.split):
                report.bad_rows.append(BadRow(r.file, r.line,
                    f"object {r.object_id} is already stored as {cls}/{split}; "
                    f"an object id cannot appear in two splits or classes"))
                continue
        f = first.setdefault(r.object_id, r)
        if f.cls != r.cls or f.split != r.split:
            report.bad_rows.append(BadRow(r.file, r.line,
                f"object {r.object_id} appears in two splits: {f.split} ({f.file}:{f.line}) "
                f"and {r.split}"))
            continue
        kept.append(r)
    return kept


def _response_ids(rows: list[_Row]) -> list[str]:
    seen: Counter = Counter()
    ids = []
    for r in rows:
        key = "\x1f".join([r.cls, r.object_id, *map(str, r.ratings), r.text])
        seen[key] += 1
        ids.append(hashlib.sha1(f"{key}\x1f{seen[key]}".encode()).hexdigest()[:20])
    return ids


def _temp_table(con, name: str, columns: dict[str, list], types: dict[str, str] | None = None
                ) -> None:
    """`columns` (equal-length lists) as the temporary table `name`: one list parameter per
    column, zipped by DuckDB's unnest (VARCHAR unless `types` says otherwise)."""
    types = types or {}
    select = ", ".join(f'unnest(${i + 1}::{types.get(c, "VARCHAR")}[]) AS "{c}"'
                       for i, c in enumerate(columns))
    con.execute(f"CREATE OR REPLACE TEMP TABLE {name} AS SELECT {select}", list(columns.values()))


def import_amt(directory: str | Path, store: Store, strict: bool = False) -> ImportReport:
    """Import every `<prefix>_<split>.csv` in `directory`; raise ImportRefused under `strict`."""
    import time
    t0 = time.perf_counter()
    directory = Path(directory)
    report = ImportReport()
    rows = _collect(directory, report)
    store.ensure_schema()
    existing = {oid: (c, s, o) for oid, c, s, o in store.rows(
        "SELECT o.object_id, o.class, s.split, s.origin FROM objects o "
        "LEFT JOIN splits s USING (object_id)")[1]}
    rows = _reject_conflicts(rows, existing, report)
    _count_duplicates(rows, report)
    report.bad_rows.sort(key=lambda b: (b.file, b.line))
    report.rows_valid = len(rows)

    per_object = Counter((r.cls, r.object_id) for r in rows)
    objects_by_class, rows_by_class = Counter(), Counter()
    for (cls, _), n in per_object.items():
        objects_by_class[cls] += 1
        rows_by_class[cls] += n
    report.objects_by_class = dict(objects_by_class)
    report.rows_by_class = dict(rows_by_class)
    report.odd_row_counts = sorted((c, o, n) for (c, o), n in per_object.items()
                                   if n != EXPECTED_ROWS_PER_OBJECT)
    if strict and report.bad_rows:
        report.strict_refused = True
        report.seconds = time.perf_counter() - t0
        raise ImportRefused(report)

    now = datetime.now(timezone.utc).replace(tzinfo=None)
    rids = _response_ids(rows)
    # Plain lists, one per column, become temporary tables (`_temp_table`): no pandas, so that
    # `import-amt` starts as light as the store (issue 40.2).
    batches = [f"amt:{r.file}" for r in rows]
    responses = {"response_id": rids, "object_id": [r.object_id for r in rows],
                 "text": [r.text for r in rows], "batch": batches}
    names = {(c, a.column): a.name for c, oc in load_schema().items() for a in oc.attributes}
    ratings: dict[str, list] = {"response_id": [], "object_id": [], "batch": [], "attribute": [],
                                "value": []}
    for i in range(6):  # attribute by attribute, the order pandas' melt gave them
        ratings["response_id"] += rids
        ratings["object_id"] += responses["object_id"]
        ratings["batch"] += batches
        ratings["attribute"] += [names[(r.cls, f"attr_{i + 1}")] for r in rows]
        ratings["value"] += [r.ratings[i] for r in rows]
    first: dict[str, tuple[str, str, str]] = {}
    for r in rows:
        first.setdefault(r.object_id, (r.cls, r.split, str(directory / r.file)))
    objects = {"object_id": list(first), "class": [v[0] for v in first.values()],
               "split": [v[1] for v in first.values()],
               "source_path": [v[2] for v in first.values()]}

    with store.write() as con:
        _temp_table(con, "new_objects", objects)
        _temp_table(con, "new_responses", responses)
        _temp_table(con, "new_ratings", ratings, {"value": "BIGINT"})
        before_obj = con.execute("SELECT count(*) FROM objects").fetchone()[0]
        before_resp = con.execute("SELECT count(*) FROM sentences").fetchone()[0]
        con.execute("INSERT OR IGNORE INTO annotators (annotator_id, role, note) VALUES "
                    "(?, 'annotator', 'anonymous AMT worker; worker ids were not released')",
                    [AMT_ANNOTATOR])
        con.execute("""
            INSERT OR IGNORE INTO objects (object_id, class, source, source_path, status,
                                           status_reason, status_by, status_at)
            SELECT object_id, class, 'amt', source_path, 'accepted',
                   'annotated object; no mesh attached yet', 'import-amt', ?
            FROM new_objects""", [now])
        con.execute("""
            INSERT OR REPLACE INTO splits (object_id, split, origin)
            SELECT object_id, split, 'given' FROM new_objects""")
        con.execute("""
            INSERT OR IGNORE INTO sentences (response_id, object_id, annotator_id, text,
                                             submitted_at, batch)
            SELECT response_id, object_id, ?, text, ?, batch FROM new_responses""",
                    [AMT_ANNOTATOR, now])
        con.execute("""
            INSERT OR IGNORE INTO ratings (response_id, object_id, annotator_id, attribute, value,
                                           submitted_at, batch)
            SELECT response_id, object_id, ?, attribute, value, ?, batch FROM new_ratings""",
                    [AMT_ANNOTATOR, now])
        report.objects_new = con.execute("SELECT count(*) FROM objects").fetchone()[0] - before_obj
        report.responses_new = (con.execute("SELECT count(*) FROM sentences").fetchone()[0]
                                - before_resp)
    report.seconds = time.perf_counter() - t0
    stamp = now.strftime("%Y%m%dT%H%M%S%f")
    atomic_write_bytes(store.reports_dir / f"import-amt-{stamp}.json", report.to_json().encode())
    return report
