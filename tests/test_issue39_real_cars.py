"""Issue 39.4: `study real-cars` refuses a --run/--baseline pairing before scoring anything
(it took 245 s of scoring before), exit 2; its page states the sample status of every split it
scores. The tiny AMT proxy store and run are test_real_cars_study's (skipped without
../shared/real and ../shared/amt)."""
from __future__ import annotations

import time

import pandas as pd
import pytest

from conftest import SHARED
from test_real_cars_study import NEEDS_SHARED, TINY, tiny_amt  # noqa: F401 (a fixture)


def test_split_status_names_every_split():
    from evaluation.studies.real_cars import split_status
    text = split_status(pd.Series(["test", "dev", "train", "holdout", "dev"]))
    lines = text.splitlines()[2:]
    assert [ln.split(" (")[0] for ln in lines] == ["- train", "- dev", "- test", "- holdout"]
    assert "dev (2 real object(s))" in text and "in-sample" in lines[0]
    assert all("out-of-sample" in ln for ln in lines[1:])


@NEEDS_SHARED
def test_pairing_is_refused_before_scoring(tiny_amt, monkeypatch, capsys):  # noqa: F811
    """A baseline that holds the real cars out, against a run that trained on them: refused
    (Refused, exit 2) in seconds, and ``measure`` is never called."""
    from dataset import snapshot
    from dataset.core.errors import EXIT_REFUSED, Refused
    from evaluation.studies import real_cars
    from training import config as C
    from training import run
    store, run_id, reals = tiny_amt
    cfg = C.resolve("demo", {**TINY, "holdout": [r.object_id for r in reals]})
    held = run.train(cfg, snapshot.load("amt-proxy-v1", store), log=lambda *a: None)["run_id"]

    def no_scoring(*args, **kwargs):
        raise AssertionError("scored before the pairing was checked")
    monkeypatch.setattr(real_cars, "measure", no_scoring)
    for argv, match in [
        (["--run", run_id, "--baseline", held], "hold the real objects out differently"),
        (["--run", held, "--baseline", run_id], "hold the real objects out differently"),
        (["--run", f"{run_id},{held}"], "mixes runs that held the real objects out"),
        (["--run", run_id, "--baseline", run_id], "--baseline names a run of --run"),
    ]:
        t0 = time.perf_counter()
        with pytest.raises(Refused, match=match) as exc:
            real_cars.main(argv + ["--shared", str(SHARED)], store=store)
        assert exc.value.exit_code == EXIT_REFUSED
        assert time.perf_counter() - t0 < 10
    assert "scoring" not in capsys.readouterr().err


@NEEDS_SHARED
def test_the_cli_exits_2_on_a_bad_pairing(tiny_amt, capsys):  # noqa: F811
    from dataset import snapshot
    from evaluation.__main__ import main
    from training import config as C
    from training import run
    store, run_id, reals = tiny_amt
    cfg = C.resolve("demo", {**TINY, "holdout": [r.object_id for r in reals], "seed": 7})
    held = run.train(cfg, snapshot.load("amt-proxy-v1", store), log=lambda *a: None)["run_id"]
    t0 = time.perf_counter()
    code = main(["--store", str(store.root), "study", "real-cars", "--run", run_id,
                 "--baseline", held, "--shared", str(SHARED)])
    assert code == 2 and time.perf_counter() - t0 < 10
    assert "hold the real objects out differently" in capsys.readouterr().err


@NEEDS_SHARED
def test_page_states_the_sample_status_of_each_split(tiny_amt, tmp_path):  # noqa: F811
    from evaluation.studies.real_cars import SPLIT_STATUS, main
    store, run_id, _ = tiny_amt
    assert main(["--run", run_id, "--shared", str(SHARED), "--docs", str(tmp_path)],
                store=store) == 0
    page = (tmp_path / "real-cars.md").read_text()
    assert "Sample status of each split scored" in page
    assert "- train (" in page and SPLIT_STATUS["train"] in page


@pytest.mark.skipif(not (SHARED / "real").is_dir(), reason=f"shared real data not found at {SHARED}")
def test_studies_read_a_binvox_only_car_as_the_import_does():
    """The real-cars and proxy-realism studies load a binvox-only car as ``import-meshes``
    stores it (placed on the model's own box, sampled on the voxelizer's lattice; issue 39.1),
    not by the old max-pooled, box-of-voxels path: the same grid, voxel for voxel."""
    import numpy as np

    from dataset.core.codec import unpack_voxels
    from dataset.curation.checks import CurationConfig
    from dataset.geometry.frames import SOURCE_ROTATIONS
    from dataset.sources.meshes import IngestTask, _ingest_binvox
    from evaluation.studies.proxy_realism import MAX_FILE_BYTES, load_real
    real = (SHARED / "real").resolve()
    loaded = {r.object_id: r for r in load_real(SHARED) if r.source == "binvox"}
    assert len(loaded) >= 2
    rotation = tuple(map(tuple, SOURCE_ROTATIONS["shapenet"].tolist()))
    for oid, r in loaded.items():
        path = next(real.glob(f"shapenet/*/{oid}/models/model_normalized.solid.binvox"))
        task = IngestTask(oid, r.class_name, str(path), str(real), rotation, MAX_FILE_BYTES,
                          CurationConfig(), (64,))
        stored = unpack_voxels(_ingest_binvox(task)["voxels"][0][1], 64).astype(bool)
        assert np.array_equal(stored, r.grid.astype(bool)), oid
