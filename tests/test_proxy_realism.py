"""Realistic AMT proxies (issue 27.3): real-car proportion tables, the generator option that
builds to them, the procedural shapes left byte-identical, and the proxy-realism study on the
shared real cars (skipped without ../shared/real)."""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from dataset.core.schema import get_class
from dataset.geometry.normalize import normalize
from dataset.geometry.voxelize import voxelize
from dataset.synthetic import proportions
from dataset.synthetic.shapes import generate, generate_from_scores

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
NEEDS_SHARED = pytest.mark.skipif(not (SHARED / "real").is_dir() or not (SHARED / "amt").is_dir(),
                                  reason=f"shared real data not found at {SHARED}")
CAR_TARGETS = {"long_short": 3.7, "curvy_boxy": 4.8, "fast_slow": 2.8, "emergency": 4.0,
               "luxury_economy": 2.9, "seats": 2.4}


def _digest(mesh) -> str:
    h = hashlib.sha256(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    return h.hexdigest()[:16]


def _grid(shape) -> np.ndarray:
    v, _ = normalize(np.asarray(shape.mesh.vertices))
    return voxelize(v, np.asarray(shape.mesh.faces), 64)


def test_procedural_shapes_and_default_proxies_are_unchanged():
    """Digests from the generator before the realism option (commit c914194): build-demo's
    shapes and a proxy without ``realism`` must stay byte-identical (the demo run is diffed)."""
    assert _digest(generate("car", 3).mesh) == "e9e86256f7162ebb"
    assert _digest(generate("couch", 3).mesh) == "960242c1587816e4"
    assert _digest(generate("airplane", 3).mesh) == "c2f6d0cebc9bade0"
    legacy = generate_from_scores("car", CAR_TARGETS, 7)
    assert _digest(legacy.mesh) == "7ec109c045db7218" and "realism" not in legacy.params


def test_amt_proxy_work_uses_the_real_table_for_cars_only():
    from dataset.demo import _proxy_work
    car = _proxy_work(("car", CAR_TARGETS, 7))
    assert car["params"]["realism"] == proportions.DEFAULT_TABLES["car"]
    couch = _proxy_work(("couch", {"seats": 3.0}, 7))
    assert "realism" not in couch["params"]   # no real couch table: procedural proportions


def test_an_ordinary_rating_no_longer_makes_an_ambulance():
    """Mean 'emergency' 4.0 (non-emergency, two raters unsure) gave a box ambulance module
    (ambulance 0.71), the rally-hatchback-as-van proxy of issue 27."""
    legacy = generate_from_scores("car", CAR_TARGETS, 7)
    real = generate_from_scores("car", CAR_TARGETS, 7, realism="real")
    assert legacy.params["ambulance"] > 0.5
    assert real.params["ambulance"] == 0.0 and not real.params["light"]
    assert abs(real.scores["emergency"] - 4.0) < 0.01


@pytest.mark.parametrize("name", sorted(proportions.RECIPES))
def test_realistic_proxies_keep_their_target_scores(name):
    names = get_class("car").attribute_names
    rng = np.random.default_rng(3)
    errors = []
    for i in range(20):
        targets = {n: float(rng.uniform(1.0, 5.0)) for n in names}
        g = generate_from_scores("car", targets, seed=i, realism=name)
        assert g.mesh.is_watertight
        assert int(np.floor(g.scores["seats"] + 0.5)) == int(np.floor(targets["seats"] + 0.5))
        errors += [abs(g.scores[n] - targets[n]) for n in names if n != "seats"]
    errors = np.asarray(errors)
    assert (errors <= 0.05).mean() >= 0.95 and errors.max() <= 0.25


@pytest.mark.parametrize("name", sorted(proportions.RECIPES))
def test_realistic_proxies_measure_closer_to_the_real_table(name):
    """On mid-range ratings (where real cars' means lie), realistic proxies' measured profiles
    are nearer the table's means, in the table's standard deviations, than procedural ones."""
    names = get_class("car").attribute_names
    stats = proportions.table(name)["stats"]
    rng = np.random.default_rng(8)
    dist = {None: [], name: []}
    for i in range(8):
        targets = {n: float(rng.uniform(2.0, 4.0)) for n in names}
        targets["emergency"] = float(rng.uniform(3.8, 5.0))
        for realism in dist:
            prof = proportions.car_profile(_grid(generate_from_scores("car", targets, i,
                                                                      realism=realism)))
            dist[realism].append([abs(prof[k] - m) / s for k, (m, s) in stats.items()])
    legacy, real = np.mean(dist[None], axis=0), np.mean(dist[name], axis=0)
    assert real.mean() < 0.6 * legacy.mean(), (legacy.round(2), real.round(2))
    for k in ("w", "h", "tumble"):
        j = proportions.CAR_FEATURES.index(k)
        assert real[j] < legacy[j], (k, legacy[j], real[j])


def test_car_profile_of_a_box():
    grid = np.zeros((64, 64, 64), bool)
    grid[10:50, 20:36, 5:15] = True    # 40 long, 16 wide, 10 tall
    p = proportions.car_profile(grid)
    assert p["w"] == pytest.approx(0.4) and p["h"] == pytest.approx(0.25)
    assert p["belt"] == pytest.approx(0.25) and p["deck"] == pytest.approx(0.25)
    assert p["g"] == 0.0 and p["tumble"] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="non-empty"):
        proportions.car_profile(np.zeros((8, 8, 8), bool))


def test_tables_are_immutable_and_validated():
    with pytest.raises(ValueError, match="never redefined"):
        proportions.register("real-cars-v1", proportions.table("real-cars-v1"))
    with pytest.raises(ValueError, match="lacks features"):
        proportions.register("test-partial", {"w": (0.4, 0.02)})
    good = proportions.table("real-cars-v1")
    bad = {"stats": dict(good["stats"], w=(float("nan"), 0.02)), "slopes": good["slopes"]}
    with pytest.raises(ValueError, match="finite"):
        proportions.register("test-nan", bad)
    with pytest.raises(ValueError, match="5 finite slopes"):
        proportions.register("test-slopes", {"stats": good["stats"],
                                             "slopes": dict(good["slopes"], h=(1.0, 2.0))})
    with pytest.raises(KeyError, match="unknown proportion table"):
        generate_from_scores("car", CAR_TARGETS, 1, realism="no-such-table")
    with pytest.raises(ValueError, match="no real-shape proportions"):
        generate_from_scores("couch", {"seats": 3.0}, 1, realism="real-cars-v1")
    with pytest.raises(ValueError, match="at least 2"):
        proportions.fit([{k: 0.1 for k in proportions.CAR_FEATURES}])


@NEEDS_SHARED
def test_frozen_tables_are_the_fits_on_the_shared_cars():
    from evaluation.studies.proxy_realism import load_real, mean_ratings
    cars = [r for r in load_real(SHARED) if r.class_name == "car"]
    ratings = mean_ratings(SHARED, "car")
    assert len(cars) >= 6
    profiles = [proportions.car_profile(r.grid) for r in cars]
    leans = [proportions.lean_inputs(ratings[r.object_id]) for r in cars]
    current = {n: r for n, r in proportions.RECIPES.items() if n not in proportions.SUPERSEDED}
    assert set(current) >= set(proportions.SUPERSEDED.values())
    for name, recipe in current.items():
        refit = proportions.fit(profiles, leans if recipe == "fitted slopes" else None)
        for part in ("stats", "slopes"):
            for k, v in refit[part].items():
                assert np.allclose(v, proportions.table(name)[part][k], atol=1e-4), (name, k)


@NEEDS_SHARED
def test_study_before_after_on_the_shared_cars(capsys):
    from evaluation.studies.proxy_realism import format_report, main, run
    result = run(SHARED, n_pool=2, log=lambda m: None)
    car = result["classes"]["car"]
    mean = {row: np.mean([v["own"] for v in res.values()]) for row, res in car["rows"].items()}
    real_real = np.mean(list(car["real_real"].values()))
    assert car["refits"] and all(car["refits"].values())
    default = next(r for r in mean if "default" in r and r.endswith("in-sample"))
    held_out = default.replace("in-sample", "leave-one-out")
    assert mean[default] > mean["before"] + 0.02
    assert mean[held_out] > mean["before"]
    assert mean[held_out] > real_real
    assert all(v["peer_rank"] is not None for res in car["rows"].values() for v in res.values())
    text = format_report(result)
    assert f"| car | {held_out} | 6 |" in text and "airplane" in text
    assert main(["--shared", str(SHARED), "--pool", "-1"]) == 1
    assert "--pool must be within" in capsys.readouterr().err


def test_the_builder_hits_the_requested_proportions():
    """Measured like the real cars, realistic proxies land on the features they were built
    to: the arched glass once made roofs measure 0.8 sd long at the front (before _BUILD_BIAS)."""
    from dataset.synthetic import car
    names = get_class("car").attribute_names
    name = proportions.DEFAULT_TABLES["car"]
    sd = np.array([proportions.table(name)["stats"][k][1] for k in proportions.CAR_FEATURES])
    rng = np.random.default_rng(0)
    diffs = []
    for i in range(16):
        targets = {n: float(rng.uniform(2.0, 4.0)) for n in names}
        targets["emergency"] = float(rng.uniform(3.8, 5.0))
        g = generate_from_scores("car", targets, i, realism=name)
        want = car._real_features(g.params)
        got = proportions.car_profile(_grid(g))
        diffs.append([got[k] - want[k] for k in proportions.CAR_FEATURES])
    bias = np.abs(np.mean(diffs, axis=0)) / sd
    # The tail deck of a hatchback follows from its glass, not set directly: the loosest.
    assert (bias < 0.5).all(), dict(zip(proportions.CAR_FEATURES, bias.round(2)))
    for k in ("h", "roof_f", "roof_r", "tumble"):
        assert bias[proportions.CAR_FEATURES.index(k)] < 0.2, (k, bias.round(2))


def _fake_shared(tmp_path: Path, binvox: bytes, csv_text: str) -> Path:
    model = tmp_path / "real" / "shapenet" / "02958343" / "abc" / "models"
    model.mkdir(parents=True)
    (model / "model_normalized.solid.binvox").write_bytes(binvox)
    (tmp_path / "amt").mkdir()
    (tmp_path / "amt" / "car_train.csv").write_text(csv_text)
    return tmp_path


def test_study_inputs_fail_with_the_file_named(tmp_path):
    from evaluation.studies.proxy_realism import mean_ratings, run
    box = np.zeros((32, 32, 32), bool)
    box[4:28, 10:22, 8:16] = True
    flat = box.transpose(0, 2, 1).ravel()   # binvox order: x, z, y
    runs = bytearray()
    i = 0
    while i < len(flat):
        j = i
        while j < len(flat) and flat[j] == flat[i] and j - i < 255:
            j += 1
        runs += bytes([int(flat[i]), j - i])
        i = j
    good = b"#binvox 1\ndim 32 32 32\ntranslate -0.5 -0.5 -0.5\nscale 1\ndata\n" + bytes(runs)
    shared = _fake_shared(tmp_path / "a", good, "abc,3,3,3,5,3,3,a car\nabc,3,x,3,5,3,3,bad\n")
    with pytest.raises(ValueError, match=r"car_train.csv:2: expected object_id, six ratings"):
        mean_ratings(shared, "car")
    shared = _fake_shared(tmp_path / "b", good[:-8], "abc,3,3,3,5,3,3,a car\n")
    with pytest.raises(ValueError, match=r"model_normalized.solid.binvox: runs cover"):
        run(shared, n_pool=0, log=lambda m: None)
    shared = _fake_shared(tmp_path / "d", good, "abc,3,3,3,5,3,3,a car\n")
    result = run(shared, n_pool=0, log=lambda m: None)   # one real car: no refit, before only
    assert list(result["classes"]["car"]["rows"]) == ["before"]
    shared = _fake_shared(tmp_path / "c", good, "xyz,3,3,3,5,3,3,another car\n")
    with pytest.raises(ValueError, match=r"without AMT ratings: \['abc'\]"):
        run(shared, n_pool=0, log=lambda m: None)
