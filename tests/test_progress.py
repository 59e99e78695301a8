"""Issue 26.12: long stages show life in a log file (plain lines at a bounded rate), and one
tqdm bar per stage on a terminal; one helper, ``dataset.core.progress.Progress``, everywhere."""
from __future__ import annotations

import io
import re

import numpy as np

from dataset.core.progress import Progress


class FakeClock:
    def __init__(self):
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def _plain(total, clock, **kw) -> tuple[Progress, io.StringIO]:
    out = io.StringIO()
    return Progress(total, "[couch] HBEONet all views", "epoch", stream=out, terminal=False,
                    clock=clock, **kw), out


def test_26_12_plain_lines_every_tenth_with_losses_elapsed_and_eta():
    clock = FakeClock()
    bar, out = _plain(100, clock)
    for epoch in range(100):
        clock.now += 1.0                      # 1 s an epoch: the 10 % rule comes first
        bar.update(train=0.5, dev=0.25)
    bar.close()
    lines = out.getvalue().splitlines()
    assert len(lines) == 10, lines            # 10 %, 20 %, ..., 100 %; close adds nothing new
    assert lines[0] == ("[couch] HBEONet all views: epoch 10/100 (10%), train 0.5000, "
                        "dev 0.2500, elapsed 10s, ETA 1m30s")
    assert lines[-1].startswith("[couch] HBEONet all views: epoch 100/100 (100%)")
    assert "ETA" not in lines[-1]


def test_26_12_slow_epochs_print_at_most_every_30_seconds_and_unknown_totals_still_report():
    clock = FakeClock()
    bar, out = _plain(None, clock)            # a job of unknown size: time is the only rule
    for _ in range(100):
        clock.now += 1.0
        bar.update()
    bar.close()
    lines = out.getvalue().splitlines()
    assert [re.search(r"elapsed (\S+)", line).group(1) for line in lines] == \
        ["30s", "1m00s", "1m30s", "1m40s"]   # three timed lines and the closing one
    assert lines[0].startswith("[couch] HBEONet all views: epoch 30, elapsed")
    clock = FakeClock()
    bar, out = _plain(1000, clock)             # 10 % would be 100 epochs: time comes first
    for _ in range(75):
        clock.now += 1.0
        bar.update()
    assert len(out.getvalue().splitlines()) == 2   # at 30 s and 60 s


def test_26_12_early_stop_and_silent_stages():
    clock = FakeClock()
    bar, out = _plain(20, clock)
    for _ in range(3):
        clock.now += 1.0
        bar.update(train=1.0)
    bar.close("early stop, best epoch 1")
    last = out.getvalue().splitlines()[-1]
    assert "epoch 3/20 (15%)" in last and last.endswith("early stop, best epoch 1")
    quiet, out = _plain(20, clock, enabled=False)
    quiet.update()
    quiet.close()
    assert out.getvalue() == ""


def test_26_12_on_a_terminal_one_bar_and_no_plain_lines():
    out = io.StringIO()
    with Progress(5, "[car] joint full wordmean:cosine", "epoch", stream=out, terminal=True) as bar:
        for _ in range(5):
            bar.update(train=0.1)
    text = out.getvalue()
    assert "[car] joint full wordmean:cosine" in text and "5/5" in text
    assert "elapsed" not in text              # tqdm's bar, not the log lines


def test_26_12_hbeonet_grounding_vbpca_and_jobs_report_when_not_on_a_terminal(capsys):
    """The real stages, with stderr captured (not a terminal): each prints progress lines."""
    from dataset.core.executor import LocalExecutor
    from training.config import HBEONetConfig
    from training.language.joint import GroundingData, GroundingModel
    from training.object.hbeonet import fit_hbeonet
    from training.object.vbpca import VBPCA
    rng = np.random.default_rng(0)
    cfg = HBEONetConfig(image_size=32, conv_widths=(4, 8), fc_sizes=(8,), max_epochs=3,
                        batch_size=8)
    fit_hbeonet(cfg, rng.random((16, 32, 32)).astype(np.float32),
                rng.normal(size=(16, 3)).astype(np.float32), log=None, desc="[couch] HBEONet")
    data = GroundingData(["a long couch", "a short couch"] * 4, np.repeat(np.arange(4), 2),
                         rng.normal(size=(4, 3)).astype(np.float32), np.arange(4),
                         rng.integers(0, 2, size=(4, 6)).astype(np.float32))
    GroundingModel(max_epochs=2, desc="[couch] joint full").fit(data, data)
    VBPCA(n_components=3, max_iter=50, verbose=True).fit(rng.normal(size=(20, 8)))
    list(LocalExecutor(1).map(abs, [(i, -i) for i in range(4)], total=4, desc="voxelize 32"))
    err = capsys.readouterr().err
    assert re.search(r"^\[couch\] HBEONet: epoch 3/3 \(100%\), train \d", err, re.MULTILINE), err
    assert re.search(r"^\[couch\] joint full: epoch 2/2 \(100%\), train", err, re.MULTILINE), err
    assert re.search(r"^VBPCA: sweep \d+/50 .*components 3, bound", err, re.MULTILINE), err
    assert re.search(r"^voxelize 32: item 4/4 \(100%\)", err, re.MULTILINE), err
