"""Presets (issue 28 point 8): the default is the best configuration measured, with the paper's
recipe beside it in every run; `--preset paper` is the paper's recipe alone."""
from training import config as C


def test_the_default_trains_the_best_measured_configuration_and_the_paper_row():
    for preset in ("demo", "benchmark"):
        cfg = C.resolve(preset)
        assert cfg.joint.variants[0] == "wordmean:infonce:soft", preset  # the run's own model
        assert C.PAPER_VARIANT in cfg.joint.variants, preset             # the baseline row
        assert cfg.hbeonet.attribute_weight == 1.0 and cfg.eval.mirror, preset
    assert C.RunConfig().joint.variants == ("wordmean:infonce:soft", C.PAPER_VARIANT)


def test_the_paper_preset_is_the_papers_recipe_alone():
    cfg = C.resolve("paper")
    assert cfg.joint.variants == (C.PAPER_VARIANT,)
    assert cfg.hbeonet.attribute_weight == 0.0 and cfg.hbeonet.arch == "paper"
    assert not cfg.eval.mirror
