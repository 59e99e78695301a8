"""Issue 39.3, familiarity that means something: every surface that flags an input as
unfamiliar says what the run's reference was, counted from the run's own snapshot and
``holdout`` (``evaluation.reference_set``), and says that a run fitted on generated shapes alone
can flag a real object too. Counting and wording on hand-made tables; the query API, the CLI and
the study page on the tiny runs of test_familiarity (procedural couches) and test_real_cars_study
(AMT proxy cars)."""
from __future__ import annotations

import numpy as np
import pandas as pd

from conftest import SHARED, run_cli
from evaluation import familiarity as F
from evaluation import reference_set as R
from evaluation.ground import Grounder
from evaluation.studies.familiarity import on_plane
from test_familiarity import couch, tiny_run  # noqa: F401 (fixtures)
from test_real_cars_study import NEEDS_SHARED, tiny_amt  # noqa: F401 (a fixture)


def _tables():
    objects = pd.DataFrame({
        "object_id": ["a", "b", "c", "d", "e", "f", "g"],
        "class": ["car", "car", "car", "car", "car", "couch", "car"],
        "source": ["proxy", "proxy", "shapenet", "proxy", "proxy", "procedural", "proxy"]})
    splits = pd.DataFrame({"object_id": list("abcdefg"),
                           "split": ["train", "train", "train", "dev", "test", "train", "train"]})
    return objects, splits


def test_counts_come_from_the_snapshot_tables_less_the_holdout():
    objects, splits = _tables()
    ref = R.count_sources(objects, splits, "car", holdout=["g"])
    assert ref.train == {"proxy": 2, "shapenet": 1} and ref.dev == {"proxy": 1}
    assert ref.n_train == 3 and not ref.generated_only
    gen = R.count_sources(objects, splits, "car", holdout=["c", "g"])
    assert gen.train == {"proxy": 2} and gen.generated_only
    assert R.count_sources(objects, splits, "couch").train == {"procedural": 1}
    assert not R.count_sources(objects, splits, "airplane").generated_only   # nothing known


def test_wording_names_the_reference_and_the_caveat():
    objects, splits = _tables()
    gen = R.count_sources(objects, splits, "car", holdout=["c"])
    assert R.unlike(gen) == "unlike the 3 generated training cars this run was fitted on"
    assert R.unlike(gen, images=True).startswith("unlike the renders of the 3 generated")
    text = F.warning("car", 3.5, 2.9, gen)
    assert text.startswith("this does not look like a car I know (unlike the renders of the 3 "
                           "generated training cars this run was fitted on)")
    assert "(familiarity 3.50 > 2.90" in text and "has seen no real car" in text
    mixed = R.count_sources(objects, splits, "car")
    assert R.unlike(mixed) == ("unlike the 4 training cars (1 real and 3 generated) this run "
                               "was fitted on")
    assert R.caveat(mixed) is None and "seen no real" not in F.warning("car", 3.5, 2.9, mixed)
    couches = R.count_sources(pd.DataFrame({"object_id": ["x", "y"], "class": "couch",
                                            "source": "procedural"}),
                              pd.DataFrame({"object_id": ["x", "y"], "split": ["train", "dev"]}),
                              "couch")
    assert "1 generated training couch this" in R.unlike(couches)
    assert "1 generated dev couch (" in R.shape_note(couches)
    # no reference known: the old plain warning
    assert F.warning("car") == "this does not look like a car I know"


def test_query_api_and_cli_say_what_the_run_was_fitted_on(tiny_run, couch, tmp_path):  # noqa: F811
    store, r = tiny_run
    g = Grounder.load(store, r.run_id, "couch")
    n_train = int(np.sum(couch.split == "train"))
    assert g.reference_set is not None and g.reference_set.train == {"procedural": n_train}
    test = couch.depth[couch.views_of("test")].astype(np.float32)
    res = g.rank("a couch with arms", [test[0], on_plane(test[:1])[0]])
    assert res.unfamiliar == [False, True]
    phrase = f"unlike the renders of the {n_train} generated training couches this run was fitted on"
    assert phrase in res.warning and "has seen no real couch" in res.warning
    from app.services.grounding import familiarity_warnings
    lines = familiarity_warnings(res, ["render", "frame"], "couch")
    assert len(lines) == 1 and lines[0].startswith("frame: ") and phrase in lines[0]
    np.save(tmp_path / "frame.npy", on_plane(test[:1])[0])
    proc = run_cli("evaluation", "query", "--run", r.run_id, "--class", "couch", "--text",
                   "a couch", str(tmp_path / "frame.npy"), "--units", "scene", store=store)
    assert proc.returncode == 0, proc.stderr
    warned = [ln for ln in proc.stdout.splitlines() if ln.startswith("warning:")]
    assert len(warned) == 1 and phrase in warned[0] and "seen no real couch" in warned[0]


@NEEDS_SHARED
def test_real_cars_page_names_the_shape_reference(tiny_amt, tmp_path):  # noqa: F811
    from evaluation.studies.real_cars import main
    from training.runs import open_run
    store, run_id, _ = tiny_amt
    ref = R.of_run(open_run(store, run_id), "car")
    assert ref.generated_only and ref.n_dev > 0
    assert main(["--run", run_id, "--shared", str(SHARED), "--docs", str(tmp_path)],
                store=store) == 0
    page = (tmp_path / "real-cars.md").read_text()
    assert (f"the run's {ref.n_dev} generated dev cars (unlike the {ref.n_train} generated "
            f"training cars this run was fitted on)") in page
    assert "the run has seen no real car, so a real car can be flagged too" in page
