"""Issue 26.4: settings out of range are refused by name, and a stage whose model or outputs are
not finite is never stored (so no later run can reuse it)."""
from __future__ import annotations

import numpy as np
import pytest

from training import config as C
from training import run, runs
from training.stages import StageStore


@pytest.mark.parametrize("flags, field", [
    (["--hbeonet.lr", "inf"], "hbeonet.lr"),
    (["--hbeonet.lr", "nan"], "hbeonet.lr"),
    (["--joint.max-epochs", "-5"], "joint.max_epochs"),
    (["--joint.max-epochs", "0"], "joint.max_epochs"),
    (["--joint.views-per-object", "-1"], "joint.views_per_object"),
    (["--joint.temperature", "0"], "joint.temperature"),
    (["--joint.batch-size", "0"], "joint.batch_size"),
    (["--joint.dropout", "1.5"], "joint.dropout"),
    (["--hbeonet.max-views", "-2"], "hbeonet.max_views"),
    (["--beo.n-components", "0"], "beo.n_components"),
    (["--eval.views-per-object", "0"], "eval.views_per_object"),
    (["--monolithic.lr=-1e-3"], "monolithic.lr"),
    (["--seed=-1"], "seed"),
    # regression: an unbounded seed failed only after the data loaded, naming VBPCA's parameter
    (["--seed", "99999999999999999999999"], "seed must be an integer >= 0 and <= 4,294,967,295"),
    (["--eval.seed", str(2**32)], "eval.seed"),
])
def test_26_4_numeric_settings_out_of_range_are_refused_by_name(flags, field, capsys):
    assert run.main(["--snapshot", "v1", *flags]) == 2   # refused before any data loads (issue 37.16)
    err = capsys.readouterr().err
    assert err.startswith("error: ") and field in err and "Traceback" not in err, err


def test_26_4_bool_is_not_a_number_and_a_folder_is_not_a_config(tmp_path, capsys):
    toml = tmp_path / "run.toml"
    toml.write_text("[joint]\nmax_epochs = true\n")
    assert run.main(["--snapshot", "v1", "--config", str(toml)]) == 2   # refused before any data loads (issue 37.16)
    err = capsys.readouterr().err
    assert "joint.max_epochs" in err and "True" in err
    with pytest.raises(ValueError, match="hbeonet.lr must be a finite number"):
        C.HBEONetConfig(lr=True)                      # the model's own config checks too
    assert run.main(["--snapshot", "v1", "--config", str(tmp_path)]) == 2   # refused (37.16)
    err = capsys.readouterr().err
    assert "a folder" in err and str(tmp_path) in err and "Traceback" not in err
    # In range still resolves, and the defaults themselves are valid.
    assert C.resolve("demo", flags={"joint": {"max_epochs": "7"}}).joint.max_epochs == 7
    for preset in C.PRESETS:
        C.resolve(preset)


def _diverged_hbeonet():
    """A real fit that diverges: a finite but absurd learning rate turns the weights to NaN."""
    from training.object.hbeonet import fit_hbeonet
    rng = np.random.default_rng(0)
    cfg = C.HBEONetConfig(image_size=32, conv_widths=(4, 8), fc_sizes=(8,), lr=1.0,
                          max_epochs=3, batch_size=8, progress=False)
    cfg.lr = 1e12   # past the setting's bound (lr <= 1, refused from the command line) on purpose
    net, _ = fit_hbeonet(cfg, rng.random((16, 32, 32)).astype(np.float32),
                         rng.normal(size=(16, 3)).astype(np.float32), log=None)
    return net


def test_26_4_a_diverged_hbeonet_is_not_stored(tmp_path):
    from training.object.hbeonet import predict
    net = _diverged_hbeonet()
    stages = StageStore(tmp_path, log=lambda *_: None)
    depth = np.random.default_rng(1).random((4, 32, 32)).astype(np.float32)
    with pytest.raises(runs.StageError, match="not finite.*nothing stored.*learning rate"):
        stages.run("couch", runs.HBEONET, {"x": 1},
                   lambda d: runs.save_hbeonet(d, net, {"class": "couch"}, predict(net, depth)))
    assert list((tmp_path / "couch").iterdir()) == []   # no stage, no temporary folder
    # The same stage with finite weights is stored and found again.
    for p in net.parameters():
        p.data.zero_()
    for b in net.buffers():
        if b.is_floating_point():
            b.data.nan_to_num_(0.0)
    stage = stages.run("couch", runs.HBEONET, {"x": 1},
                       lambda d: runs.save_hbeonet(d, net, {"class": "couch"},
                                                   np.zeros((4, 3), np.float32)))
    assert not stage.reused and runs.read_predictions(stage.path).shape == (4, 3)
    assert stages.run("couch", runs.HBEONET, {"x": 1}, lambda d: 1 / 0).reused


def test_26_4_non_finite_outputs_and_grounding_weights_are_refused(tmp_path):
    from training.language.joint import GroundingData, GroundingModel
    rng = np.random.default_rng(0)
    data = GroundingData(["a long couch", "a short couch"] * 4, np.repeat(np.arange(4), 2),
                         rng.normal(size=(4, 3)).astype(np.float32), np.arange(4),
                         rng.integers(0, 2, size=(4, 6)).astype(np.float32))
    model = GroundingModel(max_epochs=1, progress=False).fit(data, data)
    (tmp_path / "ok").mkdir()
    runs.save_grounding(tmp_path / "ok", model, {})
    assert runs.read_grounding(tmp_path / "ok").config.max_epochs == 1
    next(model.module_.parameters()).data[0] = float("inf")
    (tmp_path / "bad").mkdir()
    with pytest.raises(runs.StageError, match="not finite"):
        runs.save_grounding(tmp_path / "bad", model, {})
    assert list((tmp_path / "bad").iterdir()) == []

    class Beo:
        components_ = np.eye(3)
        mean_ = np.zeros(3)
    (tmp_path / "beo").mkdir()
    with pytest.raises(runs.StageError, match="beo"):
        runs.save_beo(tmp_path / "beo", Beo(), np.array([[1.0, np.nan, 0.0]]))
    assert list((tmp_path / "beo").iterdir()) == []
