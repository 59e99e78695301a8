"""`build-demo --classes`: one class of a preset, as the paper's scale is built here (issue 35.7).

Real stores and the real command: a tiny couch-only build, its plan, and the refusals of a class
the preset does not have."""
from __future__ import annotations

import pytest

from dataset import demo
from dataset.__main__ import main as dataset_main
from dataset.core.errors import Refused
from dataset.core.store import Store


def test_build_demo_of_one_class_builds_only_it_with_the_whole_presets_objects(tmp_path, capsys):
    root = tmp_path / "store"
    assert dataset_main(["--store", str(root), "build-demo", "--preset", "tiny", "--classes",
                         "couch", "--dry-run"]) == 0
    out = capsys.readouterr().out
    tiny = demo.PRESETS["tiny"]
    n = tiny.objects_per_class["couch"]
    assert "plan: build-demo --preset tiny --classes couch" in out, out
    assert f"objects: {n:,}" in out and f"{n * tiny.render.n_views:,} images" in out, out
    assert not root.exists()                       # the dry run wrote nothing
    assert dataset_main(["--store", str(root), "build-demo", "--preset", "tiny", "--classes",
                         "couch", "--workers", "1"]) == 0
    store = Store(root)
    objs = store.df("SELECT object_id, class FROM objects ORDER BY object_id")
    assert set(objs["class"]) == {"couch"}
    # the very objects the whole preset builds for couches: same ids (and seeds)
    assert list(objs["object_id"]) == [demo.demo_object_id("couch", i) for i in range(n)]
    views = store.df("SELECT sum(n_views) AS n FROM renders WHERE kind = 'depth'")["n"].iloc[0]
    assert views == n * tiny.render.n_views
    assert (store.snapshots_dir / demo.DEMO_VERSION).is_dir()


@pytest.mark.parametrize("classes, says", [("couch,boat", "unknown class 'boat'"),
                                           ("couch,couch", "named twice"),
                                           ("", "no class given")])
def test_an_unknown_or_repeated_class_is_refused_naming_the_known_ones(tmp_path, capsys,
                                                                       classes, says):
    root = tmp_path / "store"
    with pytest.raises(SystemExit) as exc:
        dataset_main(["--store", str(root), "build-demo", "--preset", "tiny", "--classes",
                      classes, "--dry-run"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--classes" in err and says in err and "couch, car, airplane" in err, err
    assert not root.exists()
    with pytest.raises(Refused, match=says):      # the library refuses the same way
        demo.restrict_classes(demo.PRESETS["tiny"], classes.split(","))
