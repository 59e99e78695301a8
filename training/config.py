"""The run configuration: one set of dataclasses, the only place defaults live.

    python -m training.run --snapshot v3 [--preset demo|paper] [--config run.toml] [--FLAG ...]

Precedence: the preset's values, then a TOML file, then command-line flags. Flags are derived
from the fields (``JointConfig.max_epochs`` is ``--joint.max-epochs``), so adding a field adds
its flag and its TOML key, and nothing else has to change. The resolved configuration is saved
with every model and fingerprints every stage (see ``training.stages``).

A TOML file mirrors the sections::

    classes = ["couch"]
    [hbeonet]
    max_epochs = 40
    [joint]
    variants = ["wordmean:cosine", "minilm:infonce"]
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import re
import stat
import tomllib
import types
import typing
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

CONDITIONS = ("full", "partial", "transfer")
CONDITION_NAMES = {"full": "full-view", "partial": "partial-view", "transfer": "view-transfer"}
VIEW_LABELS = ("front", "front-side", "side", "side-rear", "rear")  # the renderer's, by azimuth
ENCODERS = ("wordmean", "minilm")
LOSSES = ("cosine", "infonce")
FRONTAL = ("front", "front-side")      # view-transfer trains on these ...
TRANSFER_TEST = ("side-rear",)         # ... and is tested on these (the paper's split)
# Which HBEONet the view-transfer grounding model reads. "all": the one trained on every view of
# the training meshes -- the paper's decoupling: the object network learns from unlabeled meshes,
# only the language-annotated depth images are frontal. "frontal": the object network too saw
# frontal views only, so neither half has seen a side-rear view (stricter than the paper).
TRANSFER_NETS = ("all", "frontal")
# Depth-sensor models HBEONet can train on (``hbeonet.sensor_noise``, presets of
# ``dataset.geometry.sensor.SensorNoise``); "none" trains on the clean renders, as the paper.
SENSOR_NOISE = ("none", "kinect_v1", "kinect_v2", "realsense_d435")
ARCHS = {
    "small": dict(conv_widths=(16, 32, 64, 128), fc_sizes=(256,)),  # demo scale on a laptop
    "paper": dict(conv_widths=(32, 64, 128, 256), fc_sizes=(512, 256)),
}


# ----------------------------------------------------------------------- ranges, checked once

#: The largest seed: ``np.random.seed`` and scikit-learn's ``random_state`` (which get the
#: seed itself) take 0 .. 2**32 - 1; the seeds derived from it (seed + 1) go to hashed or
#: ``default_rng`` generators, which take any integer.
MAX_SEED = 2**32 - 1


def setting(default: Any, lo: float | None = None, hi: float | None = None, *,
            above: bool = False, below: bool = False, why: str = "") -> Any:
    """A numeric field and the range it must lie in: ``lo <= value <= hi`` (``above``/``below``
    make the bound strict). Every value must also be finite, and every size, count and rate
    has an upper bound (issue 37.9: ``--joint.hidden 10000000000`` asked torch for 280 GB,
    ``--joint.lr 1e300`` overflowed mid-training); ``why`` says what the bound protects and is
    shown in the flag's help. Checked by :func:`check_settings` whenever a configuration is
    built, so a flag, a TOML key and a direct ``HBEONetConfig(lr=...)`` meet the same rule with
    the field's name, before any data is loaded."""
    return field(default=default, metadata={"range": (lo, hi, above, below), "why": why})


# Bounds shared by several sections, each far above any setting a run has used, and low enough
# that the largest model or batch they allow still fits a workstation's memory.
MAX_OCCLUSION = 0.5       # hbeonet.occlusion: past half of a view hidden, no shape is left
MAX_EPOCHS = 100_000      # a run of more epochs takes weeks even on the demo's data
MAX_LR = 1.0              # Adam moves a weight by about lr per step: above 1 a fit diverges
LR_WHY = "Adam moves each weight by about lr per step; above 1 a fit diverges (1e300 overflows)"
MAX_LOSS_WEIGHT = 1_000.0  # past this, the other loss terms are lost in float32 rounding
LOSS_WEIGHT_WHY = "a loss term's weight; past 1,000 the other terms vanish in float32 rounding"
MAX_VIEWS = 10_000        # views per object: the renderer makes tens
MAX_STEPS = 100_000_000   # gradient steps: 10^8 steps of a 64-image batch is 1,000 paper epochs
MAX_CNN_BATCH = 4_096     # depth images per step: 4,096 x 64 x 64 x 32 channels = 2 GiB
SLOPE_WHY = "a LeakyReLU's negative slope; above 1 it amplifies what it should damp"


def _same_as(cls, name: str) -> Any:
    """A field with another dataclass's default and range: the default exists once."""
    f = cls.__dataclass_fields__[name]
    return field(default=f.default, metadata=f.metadata)


def _describe(lo, hi, above, below) -> str:
    def show(v):
        return f"{v:,}" if isinstance(v, int) else f"{v:g}"
    parts = []
    if lo is not None:
        parts.append(f"{'>' if above else '>='} {show(lo)}")
    if hi is not None:
        parts.append(f"{'<' if below else '<='} {show(hi)}")
    return " and ".join(parts) if parts else "finite"


def _check_value(value: Any, hint: Any, name: str) -> None:
    """Type first (a bool is not a number, though Python says ``True == 1``), then finiteness."""
    origin = typing.get_origin(hint)
    if origin is tuple:
        if not isinstance(value, tuple):
            raise ValueError(f"{name} must be a list, got {value!r}")
        for v in value:
            _check_value(v, typing.get_args(hint)[0], name)
        return
    if origin in (typing.Union, types.UnionType):
        if value is None:
            return
        hint = next(a for a in typing.get_args(hint) if a is not type(None))
    if hint is bool:
        ok = isinstance(value, bool)
    elif hint is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif hint is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    else:
        ok = isinstance(value, hint)
    if not ok:
        what = {int: "an integer", float: "a finite number", bool: "true or false",
                str: "a string"}.get(hint, hint.__name__)
        raise ValueError(f"{name} must be {what}, got {value!r}")


def check_settings(cfg, where: str) -> None:
    """Every field of dataclass ``cfg`` has its type and lies in its ``setting`` range; the
    error names the field (``joint.max_epochs must be an integer >= 1, got -5``)."""
    hints = typing.get_type_hints(type(cfg))
    for f in fields(cfg):
        value = getattr(cfg, f.name)
        name = f"{where}.{f.name}" if where else f.name
        if dataclasses.is_dataclass(value):
            continue  # a section checks itself when it is built
        _check_value(value, hints[f.name], name)
        bounds = f.metadata.get("range")
        if bounds is None:
            continue
        lo, hi, above, below = bounds
        for v in value if isinstance(value, tuple) else (value,):
            if ((lo is not None and (v <= lo if above else v < lo))
                    or (hi is not None and (v >= hi if below else v > hi))):
                kind = "an integer" if isinstance(v, int) else "a number"
                raise ValueError(f"{name} must be {kind} {_describe(*bounds)}, got {v!r}")


def check_sensor_noise(value: str) -> None:
    if value not in SENSOR_NOISE:
        raise ValueError(f"hbeonet.sensor_noise must be one of {', '.join(SENSOR_NOISE)}, "
                         f"got {value!r}")


class Checked:
    """Sections check their own fields when built (also by ``dataclasses.replace``)."""

    section: typing.ClassVar[str] = ""

    def __post_init__(self) -> None:
        check_settings(self, self.section)


# ----------------------------------------------------------------------- the sections

@dataclass
class BEOConfig(Checked):
    section: typing.ClassVar[str] = "beo"
    n_components: int = setting(
        300, 1, 2_000, why="capped by the training objects - 1 anyway; the loadings are 64^3 x "
                           "this many float64, 4.2 GB at 2,000 (the paper uses 300)")
    max_iter: int = setting(300, 1, MAX_EPOCHS, why="VBPCA coordinate-ascent sweeps, each a pass "
                                                    "over the training voxels")


@dataclass
class HBEONetConfig(Checked):
    """HBEONet (``training.object.hbeonet``): its input, size and training; the one place these
    defaults live. The run's ``[hbeonet]`` section (:class:`ObjectNetConfig`) exposes the
    settings a run varies and resolves to one of these (``ObjectNetConfig.hbeonet``)."""
    section: typing.ClassVar[str] = "hbeonet"
    # input (also the preprocessing, so query time matches training time)
    image_size: int = setting(64, 8, 512, why="pixels a side; the first conv stage holds batch x "
                                              "width x size^2 floats, 2 GiB at 512, 64, 32")
    margin: float = setting(0.05, 0.0, 0.5, below=True)
    depth_scale: float = setting(0.5, 0.0, 1_000.0, above=True,
                                 why="metres per input unit; past 1,000 m every object is flat")
    # architecture: one conv-BN-ReLU-maxpool stage per width, then the fully connected layers
    conv_widths: tuple[int, ...] = setting(ARCHS["paper"]["conv_widths"], 1, 1_024,
                                           why="channels per conv stage; the paper's widest is 256")
    fc_sizes: tuple[int, ...] = setting(ARCHS["paper"]["fc_sizes"], 1, 8_192,
                                        why="units per fully connected layer (the paper's widest "
                                            "is 512); 8,192^2 weights are 256 MiB")
    dropout: float = setting(0.2, 0.0, 1.0, below=True)
    # Slope of the fully connected layers' LeakyReLU; 0 is a plain ReLU. With a plain ReLU one
    # demo airplane net lost its whole 256-unit layer for two thirds of the views, which then all
    # got the same prediction (the head's bias); a small slope cannot die that way.
    fc_slope: float = setting(0.01, 0.0, 1.0, why=SLOPE_WHY)
    # optimisation
    lr: float = setting(1e-3, 0.0, MAX_LR, above=True, why=LR_WHY)
    weight_decay: float = setting(1e-5, 0.0, 1.0, why="shrinks each weight by lr x this per step")
    batch_size: int = setting(64, 1, MAX_CNN_BATCH, why="depth images per step; 4,096 x 64^2 x 32 "
                                                        "channels are 2 GiB")
    max_epochs: int = setting(25, 1, MAX_EPOCHS, why="a run of more takes weeks")
    # A budget of gradient steps (0: none, the epochs alone bound the fit). At the paper's 600
    # views an epoch of one class is thousands of steps; a budget makes runs that see different
    # numbers of views per object compare at equal work (issue 35.7). The last epoch may end
    # part-way; it is scored on dev like a whole one.
    max_steps: int = setting(0, 0, MAX_STEPS, why="gradient steps; 0 is no budget")
    patience: int = setting(5, 1, MAX_EPOCHS, why="epochs without a dev improvement before "
                                                  "stopping")
    view_loss_weight: float = setting(0.0, 0.0, MAX_LOSS_WEIGHT,  # > 0 adds the viewpoint head
                                      why=LOSS_WEIGHT_WHY)
    # Train on depth corrupted like this sensor's (SENSOR_NOISE), fresh noise per epoch and batch
    # (``training.object.sensor``); "none": the clean renders.
    sensor_noise: str = "none"
    # > 0: half the training views lose up to this share of their silhouette to a straight
    # edge, as a nearer object hides part of a scene candidate (``training.object.occlusion``)
    occlusion: float = setting(0.0, 0.0, MAX_OCCLUSION, why="past half of a view hidden, no "
                                                              "shape is left")
    # system
    seed: int = setting(0, 0, MAX_SEED)
    device: str = "auto"  # "auto" -> cuda when available, else cpu
    num_threads: int = setting(0, 0, 1_024, why="torch CPU threads during fit (0: torch's own); "
                                               "more than cores only adds contention")
    checkpoint_path: str | None = None
    progress: bool = True  # progress of the fit: a bar on a terminal, plain lines otherwise

    def __post_init__(self) -> None:
        super().__post_init__()
        check_sensor_noise(self.sensor_noise)


@dataclass
class ObjectNetConfig(Checked):
    """The run's HBEONet section: which views it sees, its size, the attribute weight, and the
    training settings a run varies (their defaults are ``HBEONetConfig``'s)."""
    section: typing.ClassVar[str] = "hbeonet"
    arch: str = "small"               # small | paper (see ARCHS)
    max_views: int = setting(0, 0, MAX_VIEWS,   # views per object to train on, drawn; 0: all
                             why="views per object; the renderer makes tens")
    max_epochs: int = _same_as(HBEONetConfig, "max_epochs")
    max_steps: int = _same_as(HBEONetConfig, "max_steps")
    patience: int = _same_as(HBEONetConfig, "patience")
    batch_size: int = _same_as(HBEONetConfig, "batch_size")
    lr: float = _same_as(HBEONetConfig, "lr")
    # > 0: the loss also weighs the error in the six attributes a ridge regression reads from
    # the coefficients (training objects' mean ratings), this many times the coefficients' own
    # variance (``training.object.hbeonet.attribute_metric``); 0 is the paper's plain MSE. 1 by
    # default: the best measured (AMT-proxy, seeds 0-2: view transfer +3.1 couch, +2.6 car, +0.7
    # airplane over the plain loss; docs/results/); `--preset paper` sets 0.
    attribute_weight: float = setting(1.0, 0.0, MAX_LOSS_WEIGHT, why=LOSS_WEIGHT_WHY)
    sensor_noise: str = _same_as(HBEONetConfig, "sensor_noise")
    occlusion: float = _same_as(HBEONetConfig, "occlusion")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.arch not in ARCHS:
            raise ValueError(f"hbeonet.arch must be one of {sorted(ARCHS)}, got {self.arch!r}")
        check_sensor_noise(self.sensor_noise)

    def hbeonet(self, seed: int) -> HBEONetConfig:
        """The network this section trains: every field both classes have, by name (none is
        forwarded by hand), the architecture's widths, and the run's seed."""
        shared = {f.name for f in fields(HBEONetConfig)} & {f.name for f in fields(self)}
        return HBEONetConfig(**{n: getattr(self, n) for n in sorted(shared)}, seed=seed,
                             **ARCHS[self.arch])


# The paper's grounding recipe (section IV-C): mean of word embeddings, cosine embedding loss.
PAPER_VARIANT = "wordmean:cosine"


@dataclass
class GroundingConfig(Checked):
    """The grounding model (paper section IV-C, ``training.language.joint.GroundingModel``):
    its size and training; the one place these defaults live."""
    section: typing.ClassVar[str] = "joint"
    hidden: int = setting(256, 1, 16_384, why="units of each branch's hidden layer (the paper "
                                              "uses 256); at 16,384 a layer's weights stay under "
                                              "300 MB")
    embed: int = setting(64, 1, 4_096, why="dimensions of the joint space (the paper uses 64)")
    leaky_slope: float = setting(0.2, 0.0, 1.0, why=SLOPE_WHY)
    dropout: float = setting(0.1, 0.0, 1.0, below=True)
    lr: float = setting(1e-4, 0.0, MAX_LR, above=True, why=LR_WHY)  # the paper's: 1e-4
    weight_decay: float = setting(0.0, 0.0, 1.0, why="shrinks each weight by lr x this per step")
    # a batch pairs each sentence with another item's input; InfoNCE scores every pair in it
    batch_size: int = setting(32, 2, 8_192, why="InfoNCE scores batch^2 pairs: 256 MiB at 8,192")
    max_epochs: int = setting(300, 1, MAX_EPOCHS, why="a run of more takes weeks")
    patience: int = setting(30, 1, MAX_EPOCHS,   # epochs without a better dev loss
                            why="epochs without a better dev loss before stopping")
    # BCE weight, per modality, next to the embedding loss
    attr_weight: float = setting(1.0, 0.0, MAX_LOSS_WEIGHT, why=LOSS_WEIGHT_WHY)
    # InfoNCE. 0.2, chosen on amt-proxy-v1's dev trials (full-view top-1, wordmean): couch
    # 52.4 / 62.1 / 61.0 / 60.2 at 0.1 / 0.2 / 0.3 / 0.5, airplane 70.8 / 71.1 at 0.2 / 0.3.
    temperature: float = setting(0.2, 0.0, 100.0, above=True,
                                 why="divides cosines in [-1, 1]; past 100 every pair scores alike")
    hard_negatives: bool = True       # InfoNCE batches pair each object with its nearest neighbour
    word_vectors: str = ""            # GloVe-format text file; empty: MiniLM's token embeddings


@dataclass
class JointConfig(GroundingConfig):
    """The run's grounding section: the model's settings and the switches compared in one run."""
    views_per_object: int = setting(5, 1, MAX_VIEWS,  # partial-view / transfer: HBEONet vectors
                                    why="HBEONet vectors per object; the renderer makes tens")
    # Each variant is "<encoder>:<loss>[:noise][:soft]". The first is the run's own model (the
    # one `evaluation query`, the Ground page and the report's figures use unless told); by
    # default the best measured, with the paper's recipe ('wordmean:cosine') beside it as the
    # baseline row of every run.
    # ":noise" adds Gaussian noise to HBEONet inputs while training, as large per coefficient as
    # HBEONet's extra error on dev views over training views (partial-view and view-transfer
    # only). ":soft" trains the attribute heads on each object's mean human rating rescaled to
    # [0, 1] instead of its binarized label: 3.4 and 5.0 are both "1" once binarized, but a
    # description tells them apart, and so can the shape.
    variants: tuple[str, ...] = ("wordmean:infonce:soft", PAPER_VARIANT)
    transfer_hbeonet: tuple[str, ...] = TRANSFER_NETS  # view-transfer: see TRANSFER_NETS

    def model(self, **changes: Any) -> GroundingConfig:
        """The model's part of this section (``changes`` applied), as the model takes it."""
        return GroundingConfig(**{**{f.name: getattr(self, f.name)
                                     for f in fields(GroundingConfig)}, **changes})


@dataclass
class MonolithicConfig(Checked):
    """The baseline without the BEO subspace: a CNN from depth straight into the joint space.
    Its size, dropout and attribute weight are the grounding model's (``[joint]``)."""
    section: typing.ClassVar[str] = "monolithic"
    enabled: bool = True
    max_views: int = setting(0, 0, MAX_VIEWS,   # views per object to train on, drawn; 0: all
                             why="views per object; the renderer makes tens")
    max_epochs: int = setting(30, 1, MAX_EPOCHS, why="a run of more takes weeks")
    patience: int = setting(6, 1, MAX_EPOCHS, why="epochs without a better dev loss before stopping")
    batch_size: int = setting(64, 2, MAX_CNN_BATCH, why="depth images per step; 4,096 x 64^2 x 32 "
                                                        "channels are 2 GiB")
    lr: float = setting(1e-3, 0.0, MAX_LR, above=True, why=LR_WHY)
    encoder: str = "wordmean"         # which sentence encoder its language branch uses

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.encoder not in ENCODERS:
            raise ValueError(f"monolithic.encoder must be one of {ENCODERS}, got {self.encoder!r}")


@dataclass
class EvalConfig(Checked):
    """How a run is scored. Part of the run's configuration (and so of its id) because a run's
    published results mean these trials: the evaluation reads it from the run it scores."""
    section: typing.ClassVar[str] = "eval"
    seed: int = setting(0, 0, MAX_SEED)                # the retrieval trials (candidates, views)
    views_per_object: int = setting(10, 1, MAX_VIEWS,  # depth images per test object
                                    why="depth images per test object; the renderer makes tens")
    multiview: int = setting(5, 1, MAX_VIEWS,   # views averaged per candidate (multi-view switch)
                             why="views averaged per candidate; the renderer makes tens")
    mirror: bool = True                # also score HBEONet averaged with the mirror image (+mirror)
    question_margin: float = setting(0.05, 0.0, 2.0)  # ask when top-2 cosines are this close


@dataclass
class RunConfig(Checked):
    snapshot: str = ""
    classes: tuple[str, ...] = ()      # empty: every class in the snapshot
    # object ids no stage trains or early-stops on (``training.data.hold_out``), e.g. the real
    # cars a study then scores as unseen; objects of the test split are never trained on anyway
    holdout: tuple[str, ...] = ()
    conditions: tuple[str, ...] = CONDITIONS
    seed: int = setting(0, 0, MAX_SEED)
    beo: BEOConfig = field(default_factory=BEOConfig)
    hbeonet: ObjectNetConfig = field(default_factory=ObjectNetConfig)
    joint: JointConfig = field(default_factory=JointConfig)
    monolithic: MonolithicConfig = field(default_factory=MonolithicConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def validate(self) -> "RunConfig":
        """What no single field can check: combinations, variants, files."""
        bad = [c for c in self.conditions if c not in CONDITIONS]
        if bad or not self.conditions:
            raise ValueError(f"conditions must be a subset of {CONDITIONS}, got {self.conditions}")
        names = tuple(parse_variant(v).name for v in self.joint.variants)
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise ValueError(f"joint.variants names {twice} more than once "
                             f"(modifiers in any order are one variant)")
        self.joint.variants = names
        if not self.joint.variants:
            raise ValueError("joint.variants is empty: nothing to train")
        bad = [n for n in self.joint.transfer_hbeonet if n not in TRANSFER_NETS]
        if bad or ("transfer" in self.conditions and not self.joint.transfer_hbeonet):
            raise ValueError(f"joint.transfer_hbeonet must be a non-empty subset of "
                             f"{TRANSFER_NETS}, got {self.joint.transfer_hbeonet}")
        if self.joint.word_vectors and not Path(self.joint.word_vectors).is_file():
            raise ValueError(f"joint.word_vectors: no such file {self.joint.word_vectors!r}")
        return self


def trained_variant(condition: str, variant: str) -> str:
    """The variant whose model a condition trains for ``variant``.

    ':noise' perturbs HBEONet's vectors; full-view reads true coefficients, so there 'X:noise'
    is the model 'X', and training it again would only repeat the same run (the default and
    benchmark variants hold both 'minilm:cosine' and 'minilm:cosine:noise')."""
    v = parse_variant(variant)
    return (v._replace(noise=False) if condition == "full" else v).name


def transfer_nets(cfg: "RunConfig") -> tuple[str, ...]:
    """The HBEONets view-transfer grounding models are trained on ('all', 'frontal')."""
    return cfg.joint.transfer_hbeonet if "transfer" in cfg.conditions else ()


class Variant(typing.NamedTuple):
    encoder: str      # wordmean | minilm
    loss: str         # cosine | infonce
    noise: bool       # calibrated noise on HBEONet inputs while training
    soft: bool        # attribute targets: mean ratings rescaled to [0, 1], not binarized labels

    @property
    def name(self) -> str:
        """The one spelling of this variant, modifiers in MODIFIERS order: stage and model names
        derive from it, so ':soft:noise' and ':noise:soft' are the same models, not two."""
        mods = [m for m in MODIFIERS if getattr(self, m)]
        return ":".join([self.encoder, self.loss, *mods])


MODIFIERS = ("noise", "soft")


def parse_variant(variant: str) -> Variant:
    """'minilm:infonce:noise' -> Variant('minilm', 'infonce', noise=True, soft=False)."""
    parts = variant.split(":")
    mods = parts[2:]
    ok = (len(parts) >= 2 and parts[0] in ENCODERS and parts[1] in LOSSES
          and all(m in MODIFIERS for m in mods) and len(set(mods)) == len(mods))
    if not ok:
        raise ValueError(f"joint variant {variant!r} must be '<encoder>:<loss>[:noise][:soft]' "
                         f"with encoder in {ENCODERS} and loss in {LOSSES}")
    return Variant(parts[0], parts[1], "noise" in mods, "soft" in mods)


PRESETS: dict[str, dict[str, Any]] = {
    # The README's main job on 2 CPU cores, within 10 minutes: the embedded default (160 objects
    # per class). HBEONet sees all 16 views of each training object for 20 epochs (on 8 views,
    # airplane view-transfer top-1 was 38.8 at seed 0; on 16, 44.2); the monolithic CNN sees 8.
    # The grounding model takes bigger batches at a proportionally larger step; the variants are
    # the defaults (the best measured on the AMT-proxy benchmark, and the paper's recipe beside
    # it). View transfer reads the all-view HBEONet, as the
    # paper does; the stricter frontal-HBEONet comparison (`--joint.transfer-hbeonet
    # all,frontal`) would take the job past 10 minutes.
    "demo": {"hbeonet": {"max_epochs": 20},
             "joint": {"batch_size": 128, "lr": 3e-4, "max_epochs": 200, "patience": 20,
                       "transfer_hbeonet": ["all"]},
             "monolithic": {"max_views": 8, "max_epochs": 10, "patience": 3}},
    # The AMT-proxy benchmark (8,699 objects, 87k sentences) on 2 CPU cores in a few hours:
    # HBEONet on 10 of each training object's 20 views, bigger batches for the grounding model
    # (the paper's learning rate), the paper's recipe against each switch, a short monolithic fit.
    "benchmark": {"hbeonet": {"max_views": 10, "max_epochs": 20, "patience": 4},
                  "joint": {"batch_size": 128, "max_epochs": 60, "patience": 6,
                            "variants": ["wordmean:infonce:soft", "wordmean:cosine",
                                         "wordmean:infonce", "minilm:cosine",
                                         "minilm:cosine:noise", "wordmean:cosine:soft"]},
                  "monolithic": {"max_views": 10, "max_epochs": 4, "patience": 2,
                                 "batch_size": 128}},
    # The paper's scale: bigger HBEONet, longer training.
    # The paper's recipe alone: plain-MSE HBEONet, the paper's grounding model, no +mirror rows.
    "paper": {"hbeonet": {"arch": "paper", "max_epochs": 60, "patience": 10,
                          "attribute_weight": 0.0},
              "joint": {"max_epochs": 500, "patience": 40, "batch_size": 64,
                        "variants": [PAPER_VARIANT]},
              "eval": {"mirror": False},
              "monolithic": {"max_epochs": 40, "patience": 8}},
}


# ----------------------------------------------------------------------- dicts, TOML, flags

def to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


def _hints(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _coerce(value: Any, hint: Any, where: str) -> Any:
    """A TOML or JSON value as the field's type, with an error naming the field."""
    origin = typing.get_origin(hint)
    if origin is tuple:
        if isinstance(value, str):
            value = [v for v in value.split(",") if v]
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{where}: expected a list, got {value!r}")
        inner = typing.get_args(hint)[0]
        return tuple(_coerce(v, inner, where) for v in value)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return None if value is None else _coerce(value, args[0], where)
    if hint is bool:
        if isinstance(value, str) and value.lower() in ("true", "1", "yes", "false", "0", "no"):
            return value.lower() in ("true", "1", "yes")
        if not isinstance(value, bool):
            raise ValueError(f"{where}: expected true or false, got {value!r}")
        return value
    if hint in (int, float) and isinstance(value, bool):  # TOML `max_epochs = true` is not 1
        raise ValueError(f"{where}: expected {hint.__name__}, got {value!r}")
    if hint in (int, float, str):
        try:
            if hint is int and isinstance(value, float) and not value.is_integer():
                raise ValueError
            return hint(value)
        except (TypeError, ValueError):
            raise ValueError(f"{where}: expected {hint.__name__}, got {value!r}") from None
    raise TypeError(f"{where}: unsupported field type {hint!r}")


def update(cfg, values: dict, where: str = "config"):
    """A copy of dataclass ``cfg`` with ``values`` (nested dicts for sections) applied."""
    hints = _hints(type(cfg))
    names = {f.name for f in fields(cfg)}
    changes = {}
    for key, value in values.items():
        if key not in names:
            raise ValueError(f"{where}: unknown key {key!r}; expected one of {sorted(names)}")
        current = getattr(cfg, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise ValueError(f"{where}.{key}: expected a section (table), got {value!r}")
            changes[key] = update(current, value, f"{where}.{key}")
        else:
            changes[key] = _coerce(value, hints[key], f"{where}.{key}")
    try:
        return replace(cfg, **changes)
    except ValueError as exc:  # a range: name where the value came from, once
        source = where.split(".")[0]
        raise ValueError(str(exc) if str(exc).startswith(source) else f"{source}: {exc}") from None


MAX_TOML_BYTES = 1 << 20  # a run's settings are a few hundred bytes


def load_toml(path: str | Path) -> dict:
    """The settings of a TOML file, checked (a regular file, at most 1 MiB) before it is read."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise ValueError(f"--config: no such file {path}") from None
    except OSError as exc:
        raise ValueError(f"--config {path}: cannot be examined ({exc.strerror})") from None
    if not stat.S_ISREG(st.st_mode):
        kind = "a folder" if stat.S_ISDIR(st.st_mode) else "not a regular file"
        raise ValueError(f"--config {path}: {kind}; expected a TOML file")
    if st.st_size > MAX_TOML_BYTES:
        raise ValueError(f"--config {path}: {st.st_size:,} bytes; a settings file is at most "
                         f"{MAX_TOML_BYTES:,}")
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_TOML_BYTES + 1)
    except OSError as exc:
        raise ValueError(f"--config {path}: cannot be read ({exc})") from None
    return parse_toml(data, path)


#: How deep a settings file may nest: a section and a list in it are two levels (``[joint]``,
#: ``variants = [...]``). tomllib parses nesting by recursion, so a file nested 100,000 deep
#: raised RecursionError (issue 37.9); it is measured on the bytes first.
MAX_TOML_DEPTH = 16

# What the depth scan looks at: strings and comments (skipped whole, brackets in them are
# text), brackets, key/value separators, dots (a dotted key nests too) and line ends. A
# multi-line string may end in up to two quotes of its own before its closing three
# (`"""a""""` is `a"`): ending it at the first three left the fourth to open a fake string
# that hid the brackets after it from the scan.
_TOML_TOKENS = re.compile(r'"""(?:[^\\]|\\.)*?"{3,5}|\'\'\'.*?\'{3,5}|"(?:[^"\\\n]|\\.)*"?'
                          r"|'[^'\n]*'?|#[^\n]*|[\[\]{}=.,\n]", re.S)


def toml_depth(text: str) -> tuple[int, int]:
    """(deepest nesting, its line) of TOML text: the open ``[``/``{`` plus the dots of the keys
    they belong to (``a.b.c = 1`` and ``[a.b.c]`` nest three deep, ``a.b = [[1]]`` four).
    Linear in the text, no recursion; strings and comments are skipped, so ``"[[["`` is text."""
    kinds: list[str] = []          # the open brackets, innermost last
    carried: list[int] = []        # per open bracket: the dots of the key it is the value of
    in_key, dots, pending, deepest, where, line, total = True, 0, 0, 0, 1, 1, 0
    for m in _TOML_TOKENS.finditer(text):
        tok = m.group()
        if tok == "\n":
            line += 1
            if not kinds:
                in_key, dots, pending = True, 0, 0
            continue
        if tok[0] in "\"'":
            line += tok.count("\n")
            continue
        if tok[0] == "#":
            continue
        if tok in "[{":
            header = tok == "[" and in_key and not kinds     # [table] or [[array of tables]]
            kinds.append(tok)
            carried.append(pending + dots)
            total += pending + dots
            pending, dots = 0, 0
            in_key = tok == "{" or header or (len(kinds) == 2 and kinds[0] == "[" and in_key)
        elif tok in "]}":
            if kinds:
                kinds.pop()
                total -= carried.pop()
            dots, in_key = 0, False
        elif tok == "=":
            pending, dots, in_key = dots, 0, False
        elif tok == ",":
            pending, dots, in_key = 0, 0, bool(kinds) and kinds[-1] == "{"
        elif tok == "." and in_key:
            dots += 1
        depth = len(kinds) + total + dots + pending   # total: sum(carried), kept linear
        if depth > deepest:
            deepest, where = depth, line
    return deepest, where


def parse_toml(data: bytes, path: str | Path) -> dict:
    """Settings from a TOML file's bytes (read by the caller, after its checks). A leading
    UTF-8 byte-order mark (Windows editors write one) is accepted; nesting deeper than
    ``MAX_TOML_DEPTH`` is refused before the parser sees it."""
    if len(data) > MAX_TOML_BYTES:
        raise ValueError(f"--config {path}: over {MAX_TOML_BYTES:,} bytes; a settings file is "
                         f"at most that")
    try:
        text = data.decode("utf-8-sig")          # -sig: without the BOM, if there is one
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    depth, line = toml_depth(text)
    if depth > MAX_TOML_DEPTH:
        raise ValueError(f"{path}: line {line}: nests {depth:,} deep; settings nest at "
                         f"most {MAX_TOML_DEPTH} deep (a section and a list are two)")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}") from None
    except (RecursionError, MemoryError):  # nesting the scan missed: the same refusal
        raise ValueError(f"{path}: nests too deep to read; settings nest at most "
                         f"{MAX_TOML_DEPTH} deep (a section and a list are two)") from None


def _limits_help(f: dataclasses.Field) -> str:
    """'; 1 .. 16,384: why' for a ranged field's help (empty for the others)."""
    bounds = f.metadata.get("range")
    if bounds is None:
        return ""
    why = f.metadata.get("why")
    return f"; {_describe(*bounds)}" + (f": {why}" if why else "")


ALIASES = {"classes": ("--class",)}  # `--class couch` reads better than `--classes couch`


def add_flags(parser: argparse.ArgumentParser, cfg=None, prefix: str = "") -> None:
    """One flag per leaf field, named after it; defaults stay None so unset flags change nothing.

    Lists are given comma-separated (``--conditions full,transfer``)."""
    cfg = cfg if cfg is not None else RunConfig()
    hints = _hints(type(cfg))
    for f in fields(cfg):
        value = getattr(cfg, f.name)
        name = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value):
            add_flags(parser, value, f"{name}.")
            continue
        flags = ("--" + name.replace("_", "-"), *ALIASES.get(name, ()))
        flag = flags[0]
        hint = hints[f.name]
        shown = ",".join(map(str, value)) if isinstance(value, tuple) else value
        limits = _limits_help(f)
        if hint is bool:
            parser.add_argument(*flags, dest=name, default=None,
                                type=lambda s, w=flag: _coerce(s, bool, w),
                                metavar="{true,false}",
                                help=f"(default {shown}, before the preset)")
        else:
            parser.add_argument(*flags, dest=name, default=None, metavar=f.name.upper(),
                                help=f"(default {shown!r}, before the preset{limits})")


def flag_values(args: argparse.Namespace) -> dict:
    """The flags given on the command line, as nested dicts for ``update``."""
    out: dict = {}
    for name, value in vars(args).items():
        if value is None or name.startswith("_"):
            continue
        node = out
        *sections, leaf = name.split(".")
        for s in sections:
            node = node.setdefault(s, {})
        node[leaf] = value
    return out


def resolve(preset: str = "demo", toml: dict | None = None, flags: dict | None = None) -> RunConfig:
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; expected one of {sorted(PRESETS)}")
    cfg = update(RunConfig(), PRESETS[preset], f"preset {preset}")
    if toml:
        cfg = update(cfg, toml, "--config")
    if flags:
        cfg = update(cfg, flags, "flag")
    return cfg.validate()
