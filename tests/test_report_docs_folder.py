"""Where `report --docs` and `study ... --docs` may write (issue 37 point 8).

They overwrote a hand-written index.md and demo.md with exit 0, wrote pages into `/` and `/etc`,
and gave a FileExistsError traceback for a file or /dev/null. Now (``evaluation.pages``) only a
new or empty folder, or one the generator wrote (its index.md carries the marker), is written
into, and only pages that carry the marker are replaced; the rest is refused (exit 2) before a
byte is written.
"""
from __future__ import annotations

import time

import pytest

from conftest import run_cli
from dataset.core.errors import EXIT_REFUSED, Refused
from dataset.core.store import Store
from evaluation import docs
from test_report_docs_only import _publish, experiments  # noqa: F401 - the fixture


@pytest.fixture
def demo_store(tmp_path):
    store = Store(tmp_path / "demo")
    _publish(store, "demo0000aaaaaaaa", "demo")
    return store


def _snapshot(folder):
    return {p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def test_37_8_a_hand_written_index_is_not_overwritten(tmp_path, demo_store, experiments):  # noqa: F811
    out = tmp_path / "notes"
    out.mkdir()
    (out / "index.md").write_text("# My notes\n\nwritten by hand\n")
    (out / "demo.md").write_text("# Demo notes\n")
    before = _snapshot(out)
    with pytest.raises(Refused, match=r"holds no generated index\.md"):
        docs.write_docs(demo_store, out, experiments, root=tmp_path)
    assert _snapshot(out) == before


def test_37_8_a_hand_written_page_in_a_results_folder_is_not_replaced(tmp_path, demo_store,
                                                                        experiments):  # noqa: F811
    out = tmp_path / "results"
    docs.write_docs(demo_store, out, experiments, root=tmp_path)       # new folder: written
    (out / "history.md").write_text("# History (hand-written)\n")    # beside the pages: kept
    docs.write_docs(demo_store, out, experiments, root=tmp_path)       # its own folder: rewritten
    assert (out / "history.md").read_text() == "# History (hand-written)\n"
    (out / "demo.md").write_text("# Demo, edited by hand\n")
    before = _snapshot(out)
    with pytest.raises(Refused, match=r"demo\.md is not a generated page"):
        docs.write_docs(demo_store, out, experiments, root=tmp_path)
    assert _snapshot(out) == before                                    # index.md untouched too
    (out / "demo.md").unlink()
    (out / "demo.md").symlink_to(tmp_path / "elsewhere.md")            # a link is no page either
    with pytest.raises(Refused, match=r"demo\.md is not a generated page"):
        docs.write_docs(demo_store, out, experiments, root=tmp_path)
    assert not (tmp_path / "elsewhere.md").exists()


def test_37_8_a_folder_of_other_files_is_refused(tmp_path, demo_store, experiments):  # noqa: F811
    """What `--docs /` and `--docs /etc` did: a folder with other things and no generated index."""
    etc = tmp_path / "etc"
    etc.mkdir()
    (etc / "passwd").write_text("root:x:0:0\n")
    with pytest.raises(Refused, match="not a folder these pages were generated into"):
        docs.write_docs(demo_store, etc, experiments, root=tmp_path)
    assert sorted(p.name for p in etc.iterdir()) == ["passwd"]
    empty = tmp_path / "empty"
    empty.mkdir()
    assert {p.name for p in docs.write_docs(demo_store, empty, experiments, root=tmp_path)} >= \
        {"index.md", "demo.md"}


@pytest.mark.parametrize("target", ["file", "/dev/null", "under-a-file"])
def test_37_8_a_file_or_device_is_refused_without_a_traceback(tmp_path, demo_store, experiments,  # noqa: F811
                                                              target):
    file = tmp_path / "results.md"
    file.write_text("mine\n")
    path = {"file": str(file), "/dev/null": "/dev/null", "under-a-file": str(file / "docs")}[target]
    proc = run_cli("evaluation", "report", "--docs", path, "--experiments", str(experiments),
                   store=demo_store)
    assert proc.returncode == EXIT_REFUSED, proc.stderr
    assert "Traceback" not in proc.stderr and "not a folder" in proc.stderr, proc.stderr
    assert file.read_text() == "mine\n"


def test_37_8_study_pages_follow_the_same_rule(tmp_path):
    from evaluation.studies.common import write_page
    own = tmp_path / "notes"
    own.mkdir()
    (own / "index.md").write_text("# my index\n")
    with pytest.raises(Refused, match="holds no generated index.md"):
        write_page(own, "real-cars", "real-cars", "Real cars", "body\n")
    assert sorted(p.name for p in own.iterdir()) == ["index.md"]
    studies = tmp_path / "studies"
    write_page(studies, "real-cars", "real-cars", "Real cars", "body\n")   # new: written
    write_page(studies, "real-cars", "real-cars", "Real cars", "body 2\n")  # its own page again
    (studies / "label-source-car.md").write_text("# by hand\n")
    with pytest.raises(Refused, match="label-source-car.md is not a generated page"):
        write_page(studies, "label-source-car", "label-source", "Label source", "body\n")
    assert (studies / "label-source-car.md").read_text() == "# by hand\n"
    results = tmp_path / "results"                          # a results folder is no study folder
    results.mkdir()
    (results / "index.md").write_text(docs.HEADER + "\n\n# Results\n")
    with pytest.raises(Refused, match="holds no generated index.md"):
        write_page(results, "real-cars", "real-cars", "Real cars", "body\n")


def test_37_8_a_study_refuses_its_docs_folder_before_any_work(tmp_path, store):
    own = tmp_path / "notes"
    own.mkdir()
    (own / "index.md").write_text("# my index\n")
    t = time.perf_counter()
    proc = run_cli("evaluation", "study", "label-source", "--class", "car", "--docs", str(own),
                   store=store)
    assert proc.returncode == EXIT_REFUSED, proc.stderr
    assert "argument --docs" in proc.stderr and "holds no generated index.md" in proc.stderr
    assert time.perf_counter() - t < 60 and (own / "index.md").read_text() == "# my index\n"


# ------------------------------------------------- --figures: no link followed, no PNG replaced

FIG = "demo0000aaaaaaaa.png"


def _hand_made_png() -> bytes:
    import io

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig = plt.figure(figsize=(1, 1))
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def test_figures_are_marked_and_replaced_only_when_the_generator_wrote_them(
        tmp_path, demo_store, experiments):  # noqa: F811
    """Before, ``--figures`` wrote into figures/ with savefig, replacing any PNG of a run's
    name; now only a PNG carrying the generator's own ``generated-by`` chunk is replaced."""
    from evaluation.pages import figure_marker
    out = tmp_path / "results"
    docs.write_docs(demo_store, out, experiments, figures=True, root=tmp_path)
    assert figure_marker(out / "figures" / FIG, out / "figures") == docs.FIGURE_MARKER
    assert f"](figures/{FIG})" in (out / "demo.md").read_text()
    docs.write_docs(demo_store, out, experiments, figures=True, root=tmp_path)   # its own: again

    # a hand-made PNG under a run's name, beside a page that does not show it: left alone
    (out / "demo.md").write_text((out / "demo.md").read_text().replace(f"figures/{FIG}", "x"))
    (out / "figures" / FIG).write_bytes(_hand_made_png())
    before = _snapshot(out)
    with pytest.raises(Refused, match=rf"{FIG} in .* is not a figure this generator wrote"):
        docs.write_docs(demo_store, out, experiments, figures=True, root=tmp_path)
    assert _snapshot(out) == before                                  # no page, no figure written


def test_a_figure_the_generated_page_shows_is_replaced_though_unmarked(
        tmp_path, demo_store, experiments):  # noqa: F811
    """Figures written before the mark existed (docs/results/figures/*.png): the generated
    page being replaced shows them, so they are this generator's and are replaced, marked."""
    from evaluation.pages import figure_marker
    out = tmp_path / "results"
    docs.write_docs(demo_store, out, experiments, figures=True, root=tmp_path)
    (out / "figures" / FIG).write_bytes(_hand_made_png())
    docs.write_docs(demo_store, out, experiments, figures=True, root=tmp_path)
    assert figure_marker(out / "figures" / FIG, out / "figures") == docs.FIGURE_MARKER


@pytest.mark.parametrize("where", ["folder", "figure"])
def test_figures_are_not_written_through_a_link(tmp_path, demo_store, experiments, where):  # noqa: F811
    """A symlinked figures/ or <run>.png: before, savefig wrote through it (outside the docs
    folder) and the pages after; now it is refused and nothing is written anywhere."""
    out = tmp_path / "results"
    docs.write_docs(demo_store, out, experiments, root=tmp_path)     # pages, no figures yet
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / FIG).write_bytes(b"precious")
    if where == "folder":
        (out / "figures").symlink_to(elsewhere, target_is_directory=True)
    else:
        (out / "figures").mkdir()
        (out / "figures" / FIG).symlink_to(elsewhere / FIG)
    before, outside = _snapshot(out), _snapshot(elsewhere)
    with pytest.raises(Refused, match="link"):
        docs.write_docs(demo_store, out, experiments, figures=True, root=tmp_path)
    assert _snapshot(out) == before and _snapshot(elsewhere) == outside
    assert (elsewhere / FIG).read_bytes() == b"precious"
    proc = run_cli("evaluation", "report", "--docs", str(out), "--figures",
                   "--experiments", str(experiments), store=demo_store)
    assert proc.returncode == EXIT_REFUSED and "Traceback" not in proc.stderr, proc.stderr
    assert (elsewhere / FIG).read_bytes() == b"precious"
