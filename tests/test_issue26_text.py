"""Issue 26.8 (id and text policy, both importers), 26.7 (reports print terminal-safe) and 26.9
(hidden mesh files get a report line; the summary counts each flagged object once)."""
from __future__ import annotations

import os

import pytest
import trimesh

from dataset.core.executor import LocalExecutor
from dataset.core.text import clean_text, id_problem, parse_ascii_int
from dataset.sources.amt import import_amt
from dataset.sources.meshes import import_meshes

ONE = LocalExecutor(1)
GOOD = "carA,3,2,1,3,3,3,A small sedan.\n"


def _import_rows(store, tmp_path, row):
    d = tmp_path / "amt"
    d.mkdir()
    (d / "car_train.csv").write_bytes((GOOD + row).encode())
    report = import_amt(d, store)
    return report, [b.reason for b in report.bad_rows]


@pytest.mark.parametrize("digit", ["\u0663", "\uff13", "\u0969", "\u00a03"])
def test_26_8_non_ascii_digits_are_not_ratings(store, tmp_path, digit):
    report, reasons = _import_rows(store, tmp_path, f"carB,{digit},2,1,3,3,3,text\n")
    assert len(reasons) == 1 and "attr_1 =" in reasons[0] and "ASCII digits" in reasons[0]
    assert report.rows_valid == 1


@pytest.mark.parametrize("text, expected", [
    ("\u200b\u200c\u200d\ufeff", "empty description"),
    ("a\x00b", "control character U+0000 at position 2"),
    ("red\x1b[31m car", "control character U+001B"),
])
def test_26_8_descriptions_zero_width_only_or_with_controls_are_refused(store, tmp_path, text,
                                                                        expected):
    _, reasons = _import_rows(store, tmp_path, f'carB,3,2,1,3,3,3,"{text}"\n')
    assert len(reasons) == 1 and expected in reasons[0], reasons


def test_26_8_description_is_nfc_normalized_and_loses_format_characters(store, tmp_path):
    _import_rows(store, tmp_path, 'carB,3,2,1,3,3,3,"cafe\u0301 \u200bcar\u202e"\n')
    text = store.df("SELECT text FROM sentences WHERE object_id = 'carB'").iloc[0, 0]
    assert text == "caf\u00e9 car"


@pytest.mark.parametrize("oid, expected", [
    ("a/b", "character '/'"), ("..", "starting with '.'"), (".hidden", "starting with '.'"),
    ("a\tb", "character '\\t'"),
    pytest.param("x" * 10_000, "10,000 characters long, over the limit of 128", id="10k-chars"),
    ("sof\u00e1", "character '\u00e1'"),
])
def test_26_8_bad_object_ids_are_refused(store, tmp_path, oid, expected):
    report, reasons = _import_rows(store, tmp_path, f'"{oid}",3,2,1,3,3,3,text\n')
    assert len(reasons) == 1 and expected in reasons[0], reasons
    assert set(store.df("SELECT object_id FROM objects").object_id) == {"carA"}
    assert len(report.summary()) < 2000  # a 10 kB id is not echoed whole


def test_26_8_policy_functions():
    assert id_problem("02958343-a.b_c") is None and id_problem("nested/plane", folders=True) is None
    assert id_problem("a//b", folders=True) and id_problem("a/../b", folders=True)
    assert parse_ascii_int(" 4\t") == 4 and parse_ascii_int("\u0663") is None
    assert clean_text("line one\r\nline two") == ("line one\nline two", None)


def test_26_8_mesh_ids_from_file_names_follow_the_policy(store, tmp_path):
    root = tmp_path / "meshes"
    (root / "sub").mkdir(parents=True)
    box = trimesh.creation.icosphere()
    for name in ("good.obj", "sub/fine.obj", "two words.obj", "caf\u00e9.obj", "x\x1b[2J.obj"):
        box.export(root / name)
    report = import_meshes(store, root, "files", class_name="couch", executor=ONE)
    refused = {os.path.basename(p): r for p, r in report.errors}
    assert set(refused) == {"two words.obj", "caf\u00e9.obj", "x\x1b[2J.obj"}
    assert all("rename the file" in r for r in refused.values())
    assert set(store.df("SELECT object_id FROM objects").object_id) == {"good", "sub/fine"}
    summary = report.summary()
    assert "\x1b" not in summary and "x\\x1b[2J.obj" in summary  # 26.7: shown, not obeyed


def test_26_7_amt_report_prints_escapes_visibly(store, tmp_path):
    d = tmp_path / "amt"
    d.mkdir()
    (d / "car_train.csv").write_text(GOOD)
    (d / "car_\x1b]0;pwned\x07.txt").write_text("x")
    report = import_amt(d, store)
    assert "\x1b" not in report.summary() and "\x07" not in report.summary()
    assert "car_\\x1b]0;pwned\\x07.txt" in report.summary()


def test_26_9_hidden_mesh_files_and_folders_get_a_report_line(store, tmp_path):
    root = tmp_path / "meshes"
    (root / ".cache").mkdir(parents=True)
    trimesh.creation.icosphere().export(root / "seen.obj")
    trimesh.creation.icosphere().export(root / ".unseen.obj")
    trimesh.creation.icosphere().export(root / ".cache" / "x.obj")
    report = import_meshes(store, root, "files", class_name="couch", executor=ONE)
    skipped = {os.path.basename(p): r for p, r in report.skipped}
    assert "hidden file" in skipped[".unseen.obj"] and "hidden folder" in skipped[".cache"]
    assert ".unseen.obj" in report.summary()


def test_26_9_flagged_counts_each_object_of_this_import_once(store, tmp_path):
    # 40 plausible couches, then an import of one box that is both too coarse (12 faces) and a
    # scale outlier: it is one flagged object, not two; earlier objects are not counted in it.
    root = tmp_path / "many"
    root.mkdir()
    for i in range(40):
        s = trimesh.creation.icosphere(subdivisions=2)
        s.apply_scale((2 + 0.01 * i, 0.9, 0.8))
        s.export(root / f"couch{i}.obj")
    first = import_meshes(store, root, "files", class_name="couch", executor=ONE)
    assert first.flagged == 0, first.summary()
    odd = tmp_path / "odd"
    odd.mkdir()
    trimesh.creation.box(extents=(200, 90, 80)).export(odd / "giant.obj")
    report = import_meshes(store, odd, "files", class_name="couch", executor=ONE)
    assert report.flagged == 1, report.summary()
    assert "1 flagged for curation" in report.summary()
    checks = store.df("SELECT check_name FROM curation_checks WHERE object_id = 'giant' "
                      "AND flagged").check_name
    assert {"face_count_low", "scale_outlier"} <= set(checks)
