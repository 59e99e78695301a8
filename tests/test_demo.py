"""The embedded default: build-demo end to end, AMT-proxy, gallery."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from PIL import Image

from conftest import AMT_DIR, require_shared, run_cli
from dataset import snapshot
from dataset.demo import PRESETS, build_amt_proxy, build_demo
from dataset.core.executor import LocalExecutor
from dataset.curation.gallery import gallery
from dataset.core.schema import get_class
from dataset.core.store import Store


def test_tiny_build_ends_in_loadable_snapshot(tiny_demo):
    store, result = tiny_demo
    assert result["errors"] == []
    snap = snapshot.load("demo-v1", store)
    n = PRESETS["tiny"].objects_per_class
    counts = snap.manifest["counts"]["objects_by_class"]
    assert counts == n  # every generated object passed curation and was frozen
    objects = snap.table("objects")
    assert set(objects.source) == {"procedural"}
    scores = objects.true_scores.map(json.loads)
    for cls, s in zip(objects["class"], scores):
        assert set(s) == set(get_class(cls).attribute_names)
        assert all(1 <= v <= 5 for v in s.values())
    ratings = snap.table("ratings")
    assert len(ratings) == sum(n.values()) * 10 * 6
    assert ratings.annotator_id.str.startswith("sim-w").all()  # worker ids are kept
    ids, vox = snap.voxels()
    assert vox.shape == (sum(n.values()), 32, 32, 32) and vox.any(axis=(1, 2, 3)).all()
    from dataset.geometry.voxelize import VOXEL_METHOD
    assert set(snap.table("voxels").method) == {VOXEL_METHOD}  # the snapshot says how they were made
    views = snap.depth_views(ids[0])
    assert views["depth"].shape == (8, 64, 64) and (views["depth"] > 0).any()
    assert set(snap.table("views").view_label) <= {"front", "front-side", "side", "side-rear",
                                                   "rear"}
    assert set(snap.table("agreement")["class"]) == set(n)


def test_generated_meshes_pass_curation(tiny_demo):
    store, _ = tiny_demo
    flagged = store.df("SELECT object_id, check_name, reason FROM curation_checks WHERE flagged")
    assert flagged.empty, flagged.to_string()
    assert set(store.df("SELECT status FROM objects").status) == {"accepted"}


def test_rebuild_is_resumable_and_idempotent(tiny_demo, tmp_path):
    import shutil
    src, _ = tiny_demo
    store = Store(tmp_path / "store")
    shutil.copytree(src.root, store.root)
    before = {t: store.df(f"SELECT count(*) FROM {t}").iloc[0, 0]
              for t in ("objects", "ratings", "voxels", "renders", "views")}
    result = build_demo(store, "tiny", LocalExecutor(1), log=lambda *_: None)
    after = {t: store.df(f"SELECT count(*) FROM {t}").iloc[0, 0] for t in before}
    assert before == after and result["new_responses"] == 0


def test_simulated_agreement_in_range(tiny_demo):
    store, _ = tiny_demo
    alphas = snapshot.load("demo-v1", store).table("agreement")["alpha_ordinal"]
    # 8 objects per class is too few for the 0.3-0.8 band (tested on 200 objects in
    # test_synthetic_annotators); here the annotators must at least agree far above chance
    assert (alphas > 0.2).mean() > 0.8


def test_gallery_png(tiny_demo, tmp_path):
    store, _ = tiny_demo
    out = gallery(store, "airplane", n=6, out=tmp_path / "g.png", size=96, columns=3)
    img = np.asarray(Image.open(out).convert("L"))
    assert img.shape[1] == 3 * 96 and img.shape[0] > 2 * 96
    assert (img < 200).mean() > 0.02  # there is something drawn, not a blank sheet
    with pytest.raises(ValueError, match="no meshes of class 'couch'"):
        gallery(Store(tmp_path / "empty"), "couch")


def test_amt_proxy_on_a_slice_of_the_real_data(tmp_path):
    require_shared(AMT_DIR)
    d = tmp_path / "amt"
    d.mkdir()
    for prefix in ("couch", "car", "plane"):
        rows = list(csv.reader(open(AMT_DIR / f"{prefix}_dev.csv", newline="")))[:40]
        with open(d / f"{prefix}_dev.csv", "w", newline="") as f:
            csv.writer(f).writerows(rows)
    store = Store(tmp_path / "store")
    result = build_amt_proxy(store, d, LocalExecutor(1))
    assert result["errors"] == []
    objs = store.df("SELECT object_id, class, source, mesh_checksum, "
                    "CAST(true_scores AS VARCHAR) AS s FROM objects")
    assert len(objs) == result["proxies"] and (objs.source == "proxy").all()
    assert objs.mesh_checksum.notna().all()
    # the proxy's count attributes follow the humans' mean rating
    means = store.df("SELECT object_id, avg(value) AS m FROM ratings WHERE attribute = 'seats' "
                     "GROUP BY 1").set_index("object_id")["m"]
    gen = objs.set_index("object_id").s.map(lambda s: json.loads(s)["seats"])
    assert np.corrcoef(means.loc[gen.index], gen)[0, 1] > 0.8
    # it goes on to a loadable snapshot with voxels and depth views for every object
    snap = snapshot.load("amt-proxy-v1", store)
    assert set(snap.table("voxels")["object_id"]) == set(objs.object_id)
    renders = snap.table("renders")
    assert set(renders[renders.kind == "depth"]["object_id"]) == set(objs.object_id)
    assert set(snap.table("splits")["split"]) == {"dev"}  # the files' own split is kept
    assert len(snap.table("sentences")) == 3 * 40 and len(snap.table("agreement")) == 18
    # a rerun keeps the proxies and the snapshot (nothing new to build)
    again = build_amt_proxy(store, d, LocalExecutor(1), log=lambda *_: None)
    assert again["proxies"] == 0 and again["errors"] == []
    assert [m["version"] for m in snapshot.list_versions(store)] == ["amt-proxy-v1"]


def test_cli_build_demo_refuses_unknown_preset(tmp_path):
    proc = run_cli("dataset", "build-demo", "--preset", "huge", store=Store(tmp_path / "s"))
    # a usage error is exit 1: exit 2 means "refused, nothing written" (issue 26 point 9)
    assert proc.returncode == 2 and "invalid choice" in proc.stderr
