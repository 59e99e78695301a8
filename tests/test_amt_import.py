"""AMT import: the real annotation set, and every kind of bad row."""
from __future__ import annotations


import pytest

from conftest import AMT_DIR, require_shared, run_cli
from dataset.sources.amt import ImportRefused, import_amt
from dataset.core.store import Store

HEADER_FREE_ROW = "{oid},3,2,1,3,3,3,A small sedan.\n"


@pytest.fixture(scope="module")
def real_store(tmp_path_factory):
    require_shared(AMT_DIR)
    store = Store(tmp_path_factory.mktemp("real") / "store")
    report = import_amt(AMT_DIR, store)
    return store, report


def test_real_counts(real_store):
    store, report = real_store
    counts = dict(store.df("SELECT class, count(*) FROM objects GROUP BY class").values)
    assert counts == {"car": 3405, "couch": 1250, "airplane": 4044}
    assert report.rows_by_class == {"car": 34050, "couch": 12500, "airplane": 40440}
    responses = dict(store.df("SELECT o.class, count(*) FROM sentences JOIN objects o "
                              "USING (object_id) GROUP BY 1").values)
    assert responses == {"car": 34050, "couch": 12500, "airplane": 40440}
    assert store.df("SELECT count(*) FROM ratings").iloc[0, 0] == 6 * 86990
    assert not report.bad_rows


def test_report_lists_odd_car_objects(real_store):
    _, report = real_store
    odd = {n for cls, _, n in report.odd_row_counts if cls == "car"}
    assert {9, 11} <= odd
    assert all(cls == "car" for cls, _, _ in report.odd_row_counts)
    assert "9 rows" in report.summary() and "11 rows" in report.summary()


def test_reimport_changes_nothing(real_store):
    store, _ = real_store
    tables = ["objects", "ratings", "sentences", "splits"]
    before = {t: store.df(f"SELECT count(*) FROM {t}").iloc[0, 0] for t in tables}
    report = import_amt(AMT_DIR, store)
    after = {t: store.df(f"SELECT count(*) FROM {t}").iloc[0, 0] for t in tables}
    assert before == after
    assert report.objects_new == 0 and report.responses_new == 0


def test_given_split_is_kept(real_store):
    store, _ = real_store
    split = store.df("SELECT s.split FROM splits s JOIN objects o USING (object_id) "
                     "WHERE o.object_id = 'a0d3a490ee1b74762a4947824596dce3'").iloc[0, 0]
    assert split == "train"  # the fixture airplane is in plane_train.csv


def _write(dirpath, name, text):
    dirpath.mkdir(parents=True, exist_ok=True)
    (dirpath / name).write_text(text)


GOOD = "".join(HEADER_FREE_ROW.format(oid="carA") for _ in range(10))


@pytest.mark.parametrize("bad_line, reason", [
    ("carB,3,2,6,3,3,3,too high\n", "attr_3 = 6 is outside the rating scale 1-5"),
    ("carB,3,2,0,3,3,3,too low\n", "attr_3 = 0 is outside the rating scale 1-5"),
    ("carB,3,2.5,1,3,3,3,fraction\n", "attr_2 = '2.5' is not an integer rating 1-5"),
    ("carB,3,x,1,3,3,3,letters\n", "attr_2 = 'x' is not an integer rating 1-5"),
    ("carB,3,2,1,3,3,missing column\n", "expected 8 columns"),
    ("carB,3,2,1,3,3,3,extra,column\n", "expected 8 columns"),
    ("carB,3,2,1,3,3,3,   \n", "empty description"),
    (",3,2,1,3,3,3,no id\n", "empty object_id"),
])
def test_bad_rows_are_rejected_with_file_and_line(tmp_path, bad_line, reason):
    d = tmp_path / "amt"
    _write(d, "car_train.csv", GOOD + bad_line)
    store = Store(tmp_path / "store")
    report = import_amt(d, store)
    assert len(report.bad_rows) == 1
    bad = report.bad_rows[0]
    assert (bad.file, bad.line) == ("car_train.csv", 11)
    assert reason in bad.reason
    assert "car_train.csv:11: " in report.summary()
    # the good rows went in, the bad one did not
    assert store.df("SELECT count(*) FROM sentences").iloc[0, 0] == 10
    assert store.df("SELECT count(*) FROM objects WHERE object_id = 'carB'").iloc[0, 0] == 0


def test_unknown_class_prefix(tmp_path):
    d = tmp_path / "amt"
    _write(d, "car_train.csv", GOOD)
    _write(d, "boat_train.csv", "b1,1,2,3,4,5,1,a boat\n")
    report = import_amt(d, Store(tmp_path / "store"))
    assert [str(b) for b in report.bad_rows] == [
        "boat_train.csv:1: unknown class prefix 'boat'; expected one of ['car', 'couch', 'plane']"]


def test_object_in_two_splits(tmp_path):
    d = tmp_path / "amt"
    _write(d, "car_train.csv", GOOD)
    _write(d, "car_test.csv", HEADER_FREE_ROW.format(oid="carA"))
    store = Store(tmp_path / "store")
    report = import_amt(d, store)
    assert len(report.bad_rows) == 1
    assert report.bad_rows[0].file == "car_test.csv" and report.bad_rows[0].line == 1
    assert "appears in two splits: train (car_train.csv:1) and test" in report.bad_rows[0].reason
    assert store.df("SELECT split FROM splits WHERE object_id='carA'").iloc[0, 0] == "train"


def test_object_in_a_split_already_stored(tmp_path):
    d1, d2 = tmp_path / "a", tmp_path / "b"
    _write(d1, "car_train.csv", GOOD)
    _write(d2, "car_dev.csv", HEADER_FREE_ROW.format(oid="carA"))
    store = Store(tmp_path / "store")
    import_amt(d1, store)
    report = import_amt(d2, store)
    assert "already stored as car/train" in report.bad_rows[0].reason


def test_strict_refuses_whole_file_and_writes_nothing(tmp_path):
    d = tmp_path / "amt"
    _write(d, "car_train.csv", GOOD + "carB,3,2,9,3,3,3,bad\n")
    store = Store(tmp_path / "store")
    with pytest.raises(ImportRefused, match=r"car_train.csv:11: attr_3 = 9"):
        import_amt(d, store, strict=True)
    for t in ("objects", "ratings", "sentences", "splits"):
        assert store.df(f"SELECT count(*) FROM {t}").iloc[0, 0] == 0


def test_cli_strict_exit_code_and_message(tmp_path):
    d = tmp_path / "amt"
    _write(d, "car_train.csv", GOOD + "carB,3,2,9,3,3,3,bad\n")
    store = Store(tmp_path / "store")
    proc = run_cli("dataset", "import-amt", str(d), "--strict", store=store)
    assert proc.returncode == 2
    assert "REFUSED (--strict)" in proc.stderr and "car_train.csv:11" in proc.stderr


def test_quoted_descriptions_with_commas_and_newlines(tmp_path):
    d = tmp_path / "amt"
    _write(d, "couch_dev.csv", 'c1,1,2,3,4,5,1,"A sofa, long, with ""arms""\nand legs"\n')
    store = Store(tmp_path / "store")
    report = import_amt(d, store)
    assert not report.bad_rows
    assert store.df("SELECT text FROM sentences").iloc[0, 0] == 'A sofa, long, with "arms"\nand legs'


def test_failure_mid_write_leaves_store_unchanged(tmp_path, monkeypatch):
    """A crash after objects and sentences were inserted rolls the whole import back."""
    from contextlib import contextmanager
    d = tmp_path / "amt"
    _write(d, "car_train.csv", GOOD)
    store = Store(tmp_path / "store")
    real_write = Store.write

    class Failing:
        def __init__(self, con):
            self.con = con
        def __getattr__(self, name):
            return getattr(self.con, name)
        def execute(self, sql, *a):
            if "INTO ratings" in sql:
                raise RuntimeError("simulated crash while inserting ratings")
            return self.con.execute(sql, *a)

    @contextmanager
    def failing_write(self):
        with real_write(self) as con:
            yield Failing(con)
    monkeypatch.setattr(Store, "write", failing_write)
    with pytest.raises(RuntimeError, match="simulated crash"):
        import_amt(d, store)
    monkeypatch.setattr(Store, "write", real_write)
    for t in ("objects", "sentences", "ratings", "splits", "annotators"):
        assert store.df(f"SELECT count(*) FROM {t}").iloc[0, 0] == 0


def test_cli_exit_code_says_rows_were_rejected(tmp_path):
    d = tmp_path / "amt"
    _write(d, "car_train.csv", GOOD + "carB,3,2,9,3,3,3,bad\n")
    store = Store(tmp_path / "store")
    proc = run_cli("dataset", "import-amt", str(d), store=store)
    assert proc.returncode == 3, proc.stderr
    assert "car_train.csv:11: attr_3 = 9" in proc.stdout and "new: 1 objects, 10 responses" in proc.stdout
    clean = tmp_path / "clean"
    _write(clean, "car_dev.csv", HEADER_FREE_ROW.format(oid="carC"))
    assert run_cli("dataset", "import-amt", str(clean), store=store).returncode == 0


def test_unterminated_quote_is_reported_where_it_opened(tmp_path):
    d = tmp_path / "amt"
    rows = [HEADER_FREE_ROW.format(oid=f"car{i}") for i in range(6)]
    rows[2] = 'car2,3,2,1,3,3,3,"A sedan, red\n'  # the quote never closes
    _write(d, "car_train.csv", "".join(rows))
    store = Store(tmp_path / "store")
    report = import_amt(d, store)
    assert [(b.file, b.line) for b in report.bad_rows] == [("car_train.csv", 3)]
    assert "never closed" in report.bad_rows[0].reason
    texts = store.df("SELECT object_id, text FROM sentences ORDER BY 1")
    assert list(texts.object_id) == ["car0", "car1", "car3", "car4", "car5"]
    assert set(texts.text) == {"A small sedan."}  # nothing was swallowed into one description
    with pytest.raises(ImportRefused, match="car_train.csv:3: a quote opened"):
        import_amt(d, Store(tmp_path / "strict"), strict=True)


def test_quote_closed_badly_costs_one_row(tmp_path):
    d = tmp_path / "amt"
    _write(d, "car_train.csv", 'car0,3,2,1,3,3,3,"open\n'
                               'car1,3,2,1,3,3,3,"quoted, fine"\n'
                               + HEADER_FREE_ROW.format(oid="car2"))
    report = import_amt(d, Store(tmp_path / "store"))
    assert [(b.line, "not closed properly" in b.reason) for b in report.bad_rows] == [(1, True)]
    assert report.rows_valid == 2


def test_byte_order_mark_is_stripped(tmp_path):
    d = tmp_path / "amt"
    d.mkdir()
    (d / "car_train.csv").write_bytes("\ufeff".encode() + GOOD.encode())
    store = Store(tmp_path / "store")
    report = import_amt(d, store)
    assert not report.bad_rows
    assert list(store.df("SELECT object_id FROM objects").object_id) == ["carA"]


def test_non_utf8_byte_is_reported_and_other_files_imported(tmp_path):
    d = tmp_path / "amt"
    d.mkdir()
    (d / "car_train.csv").write_bytes(GOOD.encode() + b"carB,3,2,1,3,3,3,caf\xe9 racer\n"
                                      + HEADER_FREE_ROW.format(oid="carC").encode())
    _write(d, "couch_dev.csv", "c1,1,2,3,4,5,1,a sofa\n")
    store = Store(tmp_path / "store")
    report = import_amt(d, store)
    assert [str(b) for b in report.bad_rows] == [
        "car_train.csv:11: not UTF-8 (byte 0xE9 at column 21); save the file as UTF-8"]
    assert sorted(store.df("SELECT object_id FROM objects").object_id) == ["c1", "carA", "carC"]
    with pytest.raises(ImportRefused, match="car_train.csv:11: not UTF-8"):
        import_amt(d, Store(tmp_path / "strict"), strict=True)
    proc = run_cli("dataset", "import-amt", str(d), store=Store(tmp_path / "cli"))
    assert proc.returncode == 3 and "Traceback" not in proc.stderr


def test_exact_duplicates_are_kept_and_counted_per_file(tmp_path):
    d = tmp_path / "amt"
    _write(d, "car_train.csv", GOOD)  # ten identical rows: nine repeat the first
    _write(d, "couch_dev.csv", "c1,1,2,3,4,5,1,a sofa\nc1,1,2,3,4,5,1,another sofa\n")
    store = Store(tmp_path / "store")
    report = import_amt(d, store)
    assert report.duplicate_rows == {"car_train.csv": 9}
    assert "9 rows repeat an earlier row exactly" in report.summary()
    assert "car_train.csv: 9" in report.summary()
    assert store.df("SELECT count(*) FROM sentences").iloc[0, 0] == 12


def test_real_duplicates_are_reported(real_store):
    _, report = real_store
    assert sum(report.duplicate_rows.values()) == 477 and report.duplicated_distinct == 434
    assert report.duplicate_rows["plane_train.csv"] == 334


def test_upper_case_names_are_imported_and_other_entries_listed(tmp_path):
    d = tmp_path / "amt"
    _write(d, "CAR_TRAIN.CSV", GOOD)
    _write(d, "notes.txt", "hello")
    (d / "old").mkdir()
    store = Store(tmp_path / "store")
    report = import_amt(d, store)
    assert report.files == ["CAR_TRAIN.CSV"] and not report.bad_rows
    assert store.df("SELECT split FROM splits WHERE object_id = 'carA'").iloc[0, 0] == "train"
    assert dict(report.skipped_files) == {"notes.txt": "not a .csv file",
                                          "old": "a folder (import-amt does not look inside)"}
    assert "notes.txt: not a .csv file" in report.summary()


def test_a_relative_folder_with_dotdot_is_imported(tmp_path):
    """Regression: `import-amt ../shared/amt` reported every file 'does not exist' (the
    listed path, already spelled from the folder, was joined to the folder a second time)."""
    import os
    from conftest import REPO
    d = tmp_path / "amt"
    _write(d, "car_train.csv", GOOD)
    store = Store(tmp_path / "store")
    rel = os.path.relpath(d, REPO)
    assert rel.startswith("..")
    proc = run_cli("dataset", "import-amt", rel, store=store)
    assert proc.returncode == 0, proc.stderr + proc.stdout
    assert "does not exist" not in proc.stdout + proc.stderr
    assert store.df("SELECT count(*) FROM sentences").iloc[0, 0] == GOOD.count("\n")


def test_build_amt_proxy_on_a_folder_without_annotations_is_one_clear_error(tmp_path):
    """Regression: it went on to shapes and renders and ended in 'no accepted objects'."""
    from dataset.core.errors import GroundingError
    from dataset.demo import build_amt_proxy
    _write(tmp_path / "bad", "car_train.csv", "carB,3,2,9,3,3,3,bad\n")
    store = Store(tmp_path / "store")
    with pytest.raises(GroundingError, match=r"no annotation rows could be read from .*bad "
                                             r"\(car_train.csv:1: attr_3 = 9"):
        build_amt_proxy(store, tmp_path / "bad")
    assert store.df("SELECT count(*) FROM objects").iloc[0, 0] == 0
