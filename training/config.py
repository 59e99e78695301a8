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
import tomllib
import types
import typing
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from training.object.hbeonet import HBEONetConfig

CONDITIONS = ("full", "partial", "transfer")
CONDITION_NAMES = {"full": "full-view", "partial": "partial-view", "transfer": "view-transfer"}
ENCODERS = ("wordmean", "minilm")
LOSSES = ("cosine", "infonce")
FRONTAL = ("front", "front-side")      # view-transfer trains on these ...
TRANSFER_TEST = ("side-rear",)         # ... and is tested on these (the paper's split)
# Which HBEONet the view-transfer grounding model reads. "all": the one trained on every view of
# the training meshes -- the paper's decoupling: the object network learns from unlabeled meshes,
# only the language-annotated depth images are frontal. "frontal": the object network too saw
# frontal views only, so neither half has seen a side-rear view (stricter than the paper).
TRANSFER_NETS = ("all", "frontal")
ARCHS = {
    "small": dict(conv_widths=(16, 32, 64, 128), fc_sizes=(256,)),  # demo scale on a laptop
    "paper": dict(conv_widths=(32, 64, 128, 256), fc_sizes=(512, 256)),
}


@dataclass
class BEOConfig:
    n_components: int = 300           # capped by the number of training objects - 1
    max_iter: int = 300               # VBPCA coordinate-ascent sweeps


@dataclass
class ObjectNetConfig:
    """HBEONet: which views it sees and its size; the rest is ``HBEONetConfig``."""
    arch: str = "small"               # small | paper (see ARCHS)
    max_views: int = 0                # views per object to train on, drawn per object; 0: all
    max_epochs: int = 25
    patience: int = 5
    batch_size: int = 64
    lr: float = 1e-3
    # > 0: the loss also weighs the error in the six attributes a ridge regression reads from
    # the coefficients (training objects' mean ratings), this many times the coefficients' own
    # variance (``training.object.hbeonet.attribute_metric``); 0 is the paper's plain MSE.
    attribute_weight: float = 0.0

    def hbeonet(self, seed: int) -> HBEONetConfig:
        return replace(HBEONetConfig(), max_epochs=self.max_epochs, patience=self.patience,
                       batch_size=self.batch_size, lr=self.lr, seed=seed, progress=True,
                       **ARCHS[self.arch])


@dataclass
class JointConfig:
    """The grounding model (paper section IV-C) and the switches compared in one run."""
    hidden: int = 256
    embed: int = 64
    leaky_slope: float = 0.2
    dropout: float = 0.1
    lr: float = 1e-4                  # the paper's Adam learning rate
    weight_decay: float = 0.0
    batch_size: int = 32
    max_epochs: int = 300
    patience: int = 30                # epochs without a better dev loss before stopping
    attr_weight: float = 1.0          # BCE weight, per modality, next to the embedding loss
    # InfoNCE. 0.2, chosen on amt-proxy-v1's dev trials (full-view top-1, wordmean): couch
    # 52.4 / 62.1 / 61.0 / 60.2 at 0.1 / 0.2 / 0.3 / 0.5, airplane 70.8 / 71.1 at 0.2 / 0.3.
    temperature: float = 0.2
    hard_negatives: bool = True       # InfoNCE batches pair each object with its nearest neighbour
    views_per_object: int = 5         # partial-view / transfer: HBEONet vectors per training object
    # Each variant is "<encoder>:<loss>[:noise][:soft]"; the first is the paper's recipe.
    # ":noise" adds Gaussian noise to HBEONet inputs while training, as large per coefficient as
    # HBEONet's extra error on dev views over training views (partial-view and view-transfer
    # only). ":soft" trains the attribute heads on each object's mean human rating rescaled to
    # [0, 1] instead of its binarized label: 3.4 and 5.0 are both "1" once binarized, but a
    # description tells them apart, and so can the shape.
    variants: tuple[str, ...] = ("wordmean:cosine", "wordmean:infonce", "minilm:cosine",
                                 "minilm:infonce", "wordmean:cosine:noise", "minilm:cosine:noise")
    word_vectors: str = ""            # GloVe-format text file; empty: MiniLM's token embeddings
    transfer_hbeonet: tuple[str, ...] = TRANSFER_NETS  # view-transfer: see TRANSFER_NETS


@dataclass
class MonolithicConfig:
    """The baseline without the BEO subspace: a CNN from depth straight into the joint space."""
    enabled: bool = True
    max_views: int = 0                # views per object to train on, drawn per object; 0: all
    max_epochs: int = 30
    patience: int = 6
    batch_size: int = 64
    lr: float = 1e-3
    encoder: str = "wordmean"         # which sentence encoder its language branch uses


@dataclass
class EvalConfig:
    seed: int = 0                      # the retrieval trials (candidates, views)
    views_per_object: int = 10         # depth images per test object; one drawn per trial
    multiview: int = 5                 # views averaged per candidate by the multi-view switch
    mirror: bool = True                # also score HBEONet averaged with the mirror image (+mirror)
    question_margin: float = 0.05      # ask a clarifying question when top-2 scores are this close


@dataclass
class RunConfig:
    snapshot: str = ""
    classes: tuple[str, ...] = ()      # empty: every class in the snapshot
    conditions: tuple[str, ...] = CONDITIONS
    seed: int = 0
    beo: BEOConfig = field(default_factory=BEOConfig)
    hbeonet: ObjectNetConfig = field(default_factory=ObjectNetConfig)
    joint: JointConfig = field(default_factory=JointConfig)
    monolithic: MonolithicConfig = field(default_factory=MonolithicConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def validate(self) -> "RunConfig":
        bad = [c for c in self.conditions if c not in CONDITIONS]
        if bad or not self.conditions:
            raise ValueError(f"conditions must be a subset of {CONDITIONS}, got {self.conditions}")
        if self.hbeonet.arch not in ARCHS:
            raise ValueError(f"hbeonet.arch must be one of {sorted(ARCHS)}, got {self.hbeonet.arch!r}")
        w = self.hbeonet.attribute_weight
        if not (w >= 0 and w < float("inf")):  # NaN fails too
            raise ValueError(f"hbeonet.attribute_weight must be a finite number >= 0, got {w}")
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
        if self.monolithic.encoder not in ENCODERS:
            raise ValueError(f"monolithic.encoder must be one of {ENCODERS}")
        if self.joint.word_vectors and not Path(self.joint.word_vectors).is_file():
            raise ValueError(f"joint.word_vectors: no such file {self.joint.word_vectors!r}")
        return self


def joint_stage(condition: str, variant: str, net: str | None = None) -> str:
    """The stage name of one grounding model: 'joint-partial-wordmean-cosine'.

    The name is that of the model actually trained (``trained_variant``), so two variants that
    train the same model share one stage. View-transfer names which HBEONet it read (``net``,
    see TRANSFER_NETS): the frontal one keeps the plain name, which runs from before the switch
    used for it, so their manifests still mean what they meant; the all-view one is
    'joint-transfer-allviews-...'."""
    tag = "allviews-" if condition == "transfer" and net == "all" else ""
    return f"joint-{condition}-{tag}{trained_variant(condition, variant).replace(':', '-')}"


def trained_variant(condition: str, variant: str) -> str:
    """The variant whose model a condition trains for ``variant``.

    ':noise' perturbs HBEONet's vectors; full-view reads true coefficients, so there 'X:noise'
    is the model 'X', and training it again would only repeat the same run (the default and
    benchmark variants hold both 'minilm:cosine' and 'minilm:cosine:noise')."""
    v = parse_variant(variant)
    return (v._replace(noise=False) if condition == "full" else v).name


def legacy_stage_alias(name: str) -> str | None:
    """Today's name of a stage that runs from before ``trained_variant`` trained separately:
    'joint-full-minilm-cosine-noise' -> 'joint-full-minilm-cosine'; None for any other name."""
    if name.startswith("joint-full-") and "-noise" in name:
        return name.replace("-noise", "", 1)
    return None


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
    # The grounding model takes bigger batches at a proportionally larger step, and compares the
    # paper's recipe with the MiniLM encoder trained with calibrated noise (the AMT-proxy
    # benchmark compares them all). View transfer reads the all-view HBEONet, as the
    # paper does; the stricter frontal-HBEONet comparison (`--joint.transfer-hbeonet
    # all,frontal`) would take the job past 10 minutes.
    "demo": {"hbeonet": {"max_epochs": 20},
             "joint": {"batch_size": 128, "lr": 3e-4, "max_epochs": 200, "patience": 20,
                       "variants": ["wordmean:cosine", "minilm:cosine:noise"],
                       "transfer_hbeonet": ["all"]},
             "monolithic": {"max_views": 8, "max_epochs": 10, "patience": 3}},
    # The AMT-proxy benchmark (8,699 objects, 87k sentences) on 2 CPU cores in a few hours:
    # HBEONet on 10 of each training object's 20 views, bigger batches for the grounding model
    # (the paper's learning rate), the paper's recipe against each switch, a short monolithic fit.
    "benchmark": {"hbeonet": {"max_views": 10, "max_epochs": 20, "patience": 4},
                  "joint": {"batch_size": 128, "max_epochs": 60, "patience": 6,
                            "variants": ["wordmean:cosine", "wordmean:infonce", "minilm:cosine",
                                         "minilm:cosine:noise", "wordmean:cosine:soft",
                                         "wordmean:infonce:soft"]},
                  "monolithic": {"max_views": 10, "max_epochs": 4, "patience": 2,
                                 "batch_size": 128}},
    # The paper's scale: bigger HBEONet, longer training.
    "paper": {"hbeonet": {"arch": "paper", "max_epochs": 60, "patience": 10},
              "joint": {"max_epochs": 500, "patience": 40, "batch_size": 64},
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
    return replace(cfg, **changes)


def load_toml(path: str | Path) -> dict:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ValueError(f"--config: no such file {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}") from None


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
        shown = ",".join(value) if isinstance(value, tuple) else value
        if hint is bool:
            parser.add_argument(*flags, dest=name, default=None,
                                type=lambda s, w=flag: _coerce(s, bool, w),
                                metavar="{true,false}",
                                help=f"(default {shown}, before the preset)")
        else:
            parser.add_argument(*flags, dest=name, default=None, metavar=f.name.upper(),
                                help=f"(default {shown!r}, before the preset)")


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
