"""The nearest-neighbour baseline searched over a streamed database (issue 35.7).

Regression: at 600 views per object the evaluation preprocessed every training view at once
(525,000 couch views, 17 GB) for this baseline, and the 600-view study's run was killed for
memory at 20 GB after its training had finished. The database is now read in chunks.
"""
from __future__ import annotations

import numpy as np
import pytest

from evaluation import baselines


def _brute(db: np.ndarray, q: np.ndarray) -> np.ndarray:
    d = ((q[:, None, :].astype(np.float64) - db[None, :, :]) ** 2).sum(-1)
    return d.argmin(axis=1)


def test_known_answer_on_a_line():
    db = np.array([[0.0], [10.0], [20.0], [30.0]], np.float32)
    q = np.array([[1.0], [14.0], [16.0], [29.0], [-5.0], [100.0]], np.float32)
    assert baselines.nearest_neighbour(db, q).tolist() == [0, 1, 2, 3, 0, 3]


@pytest.mark.parametrize("sizes", [(1000,), (7, 300, 0, 693), (1,) * 40 + (960,)])
def test_chunks_give_the_rows_of_the_whole_array(sizes):
    rng = np.random.default_rng(3)
    db = rng.normal(size=(1000, 2, 4, 4)).astype(np.float32)   # images, flattened inside
    q = rng.normal(size=(37, 2, 4, 4)).astype(np.float32)
    cuts = np.cumsum((0,) + sizes)
    chunks = (db[a:b] for a, b in zip(cuts[:-1], cuts[1:]))
    got = baselines.nearest_neighbour(chunks, q, batch=8)
    np.testing.assert_array_equal(got, baselines.nearest_neighbour(db, q))
    np.testing.assert_array_equal(got, _brute(db.reshape(1000, -1), q.reshape(37, -1)))


def test_a_tie_across_chunks_keeps_the_first_row():
    db = np.array([[5.0, 5.0], [0.0, 0.0], [9.0, 9.0], [0.0, 0.0]], np.float32)
    q = np.zeros((1, 2), np.float32)
    assert baselines.nearest_neighbour(iter([db[:2], db[2:]]), q).tolist() == [1]
    assert baselines.nearest_neighbour(iter([db[:1], db[1:2], db[3:]]), q).tolist() == [1]


def test_an_empty_database_is_refused_and_no_query_is_no_answer():
    with pytest.raises(ValueError, match="database is empty"):
        baselines.nearest_neighbour(iter([np.zeros((0, 3), np.float32)]), np.ones((2, 3)))
    assert baselines.nearest_neighbour(np.ones((4, 3)), np.zeros((0, 3))).shape == (0,)


def test_the_evaluation_streams_the_training_views(ci_tiny_run, monkeypatch):
    """The evaluation's nearest-neighbour rows are the same as the whole-array search's, and
    no read of the depth views asks for more than one chunk of the training views."""
    from evaluation import evaluate
    from training.object.preprocess import preprocess_depth
    from training.runs import open_run
    run = open_run(ci_tiny_run, "latest")
    cfg = run.config
    data = run.class_data("couch")
    beo = run.beo("couch")
    coeffs, nets = evaluate.snapshot_inputs(run, "couch", data, True, beo)
    hb = cfg.hbeonet.hbeonet(cfg.seed)
    tr = data.views_of("train", None, cfg.hbeonet.max_views, cfg.seed)
    assert len(tr) > 6, "the tiny run has too few training views to cut into chunks"

    chunk = 4
    monkeypatch.setattr(evaluate, "NN_CHUNK", chunk)
    sizes: list[int] = []   # views asked for by each read of the depth views
    kind = type(data.views())
    read, object_views = kind.read, kind.object_views

    def counted_read(self, rows, *args, **kwargs):
        sizes.append(len(np.atleast_1d(rows)))
        return read(self, rows, *args, **kwargs)

    def counted_object_views(self, obj, local=None, *args, **kwargs):
        out = object_views(self, obj, local, *args, **kwargs)
        sizes.append(len(out) if out is not None else 0)
        return out
    monkeypatch.setattr(kind, "read", counted_read)
    monkeypatch.setattr(kind, "object_views", counted_object_views)
    out = evaluate.Rows("t", [])
    evaluate.object_metrics(out, data, beo, coeffs, nets, cfg, lambda *_: None)
    monkeypatch.undo()

    got = {(r["condition"], r["model"]): r["value"] for r in out.rows if r["metric"] == "iou"}
    from evaluation import metrics
    from evaluation.retrieval import test_views
    test = data.objects_in("test")
    fixed = test_views(data.view_object, data.view_label, test, data.object_ids,
                       cfg.eval.views_per_object, cfg.eval.seed, None)
    te = np.concatenate(list(fixed.values()))
    # the fixed test views are read whole (they are the queries); training views a chunk at a time
    assert sizes and max(sizes) <= max(chunk, len(te)) < len(tr), (sizes, len(te), len(tr))
    # the whole-array search, as the evaluation did it before
    prep = lambda rows: preprocess_depth(data.depth[rows], hb.image_size, hb.margin,  # noqa: E731
                                         hb.depth_scale)
    nn = data.view_object[tr][baselines.nearest_neighbour(prep(tr), prep(te))]
    truth = data.view_object[te]
    want = metrics.voxel_iou(data.voxels[truth].reshape(len(te), -1),
                             data.voxels[nn].reshape(len(te), -1)).mean()
    assert got[("partial-view", "nearest-neighbour")] == pytest.approx(want, abs=1e-9)
