"""What a run's familiarity was measured against, in words a user can act on (issue 39.3).

A familiarity flag ("this does not look like a car I know") only means something next to what
the run knows. A run fitted on AMT proxies or procedural shapes alone has seen no real object of
its class: its BEO reconstructs every real car worse than any of its dev proxies (the shape side
called 0 % of the shared real cars familiar against 100 % of their proxies,
``docs/studies/real-cars*.md``), and its image side passes only some clean renders of real cars
(87 %, issue 39). Such a flag says "unlike my generated training set", not "not a car"; the
warning has to say which, or a user throws away a good real shape.

Recalibrating the shape threshold does not make the flag actionable: on the runs of
``experiments/amt-proxy-real-cars-holdout.toml`` the six shared real cars score 17-60 (in units
of a dev proxy's median reconstruction error, ``familiarity.shape_scores``) and every one of
their own proxies passes, so the score measures "how far from the generated family", which a
threshold chosen on generated dev objects cannot turn into "is this a car"; the measured
separation is in ``docs/studies/real-cars*.md``. What a user can act on is the reference, so
this module says it, from the run's own snapshot and ``holdout``: how many training (and dev)
objects of the class, and whether they were generated or real.

One owner of the wording: ``unlike`` (the phrase), ``caveat`` (what a generated-only reference
means for a real input) and ``image_warning`` / ``shape_note`` (the sentences the CLI, the query
API, the Ground page and the studies print). ``evaluation.familiarity.warning`` delegates here.
"""
from __future__ import annotations

from dataclasses import dataclass, field

#: The objects table's sources (docs/schema.md) that this project generated: procedural shapes
#: (``build-demo``) and proxies built from ratings (``build-amt-proxy``). Every other source is
#: a shape made by people or sensors (``evaluation.protocol.SOURCE_GROUPS``).
GENERATED_SOURCES = frozenset({"procedural", "proxy"})


@dataclass(frozen=True)
class ReferenceSet:
    """The objects of one class a run was fitted on (train) and calibrated on (dev), counted by
    the objects table's ``source``; held-out objects (the run's ``holdout``) are in neither."""
    class_name: str
    train: dict[str, int] = field(default_factory=dict)
    dev: dict[str, int] = field(default_factory=dict)

    @property
    def n_train(self) -> int:
        return sum(self.train.values())

    @property
    def n_dev(self) -> int:
        return sum(self.dev.values())

    @property
    def generated_only(self) -> bool:
        """True when every training and dev object was generated (none real): a real shape or
        image is then unlike all of them by construction."""
        return bool(self.train) and set(self.train) | set(self.dev) <= GENERATED_SOURCES


def count_sources(objects, splits, class_name: str, holdout=()) -> ReferenceSet:
    """The ``ReferenceSet`` of ``class_name`` from a snapshot's objects (object_id, class,
    source) and splits (object_id, split) tables: train and dev objects by source, the train and
    dev objects named in ``holdout`` left out (``training.data.hold_out`` moves them away)."""
    obj = objects[objects["class"] == class_name][["object_id", "source"]]
    merged = obj.merge(splits[["object_id", "split"]], on="object_id", how="inner")
    merged = merged[~merged["object_id"].isin(set(holdout))]
    counts = {s: {str(k): int(v) for k, v in
                  merged[merged["split"] == s]["source"].fillna("unknown").value_counts()
                  .sort_index().items()}
              for s in ("train", "dev")}
    return ReferenceSet(class_name, counts["train"], counts["dev"])


def of_run(run, class_name: str) -> ReferenceSet:
    """The ``ReferenceSet`` of a trained run's class, from its own snapshot and ``holdout``
    (the run's metadata; no array is loaded)."""
    snap = run.snapshot()
    return count_sources(snap.table("objects"), snap.table("splits"), class_name,
                         run.config.holdout)


def of_run_or_none(run, class_name: str) -> ReferenceSet | None:
    """``of_run``, or None where the run's snapshot cannot be read (the wording then falls
    back to no reference; the familiarity check itself says why it is unavailable)."""
    from dataset.core.catalog import SnapshotError
    try:
        return of_run(run, class_name)
    except (KeyError, FileNotFoundError, ValueError, OSError, SnapshotError):  # no such snapshot
        return None


def _kind(sources: dict[str, int]) -> str:
    """'generated', 'real' or 'real and generated' for a split's source counts."""
    gen = sum(v for k, v in sources.items() if k in GENERATED_SOURCES)
    real = sum(sources.values()) - gen
    if gen and real:
        return f"{real:,} real and {gen:,} generated"
    return "generated" if gen else "real"


def _plural(class_name: str, n: int) -> str:
    if n == 1:
        return class_name
    return class_name + ("es" if class_name.endswith(("ch", "sh", "s", "x")) else "s")


def unlike(ref: ReferenceSet | None, images: bool = False) -> str:
    """The reference in one phrase: 'unlike the 2,380 generated training cars this run was
    fitted on' (``images``: '... the renders of the ...')."""
    if ref is None or not ref.n_train:
        return "unlike the objects this run was trained on"
    kind = _kind(ref.train)
    if kind.startswith(tuple("0123456789")):   # mixed: "the 1,200 training cars (800 real ...)"
        what = f"{ref.n_train:,} training {_plural(ref.class_name, ref.n_train)} ({kind})"
    else:
        what = f"{ref.n_train:,} {kind} training {_plural(ref.class_name, ref.n_train)}"
    return f"unlike {'the renders of ' if images else ''}the {what} this run was fitted on"


def caveat(ref: ReferenceSet | None) -> str | None:
    """What a generated-only reference means for a real input, or None (a reference with real
    objects, or none known)."""
    if ref is None or not ref.generated_only:
        return None
    c = ref.class_name
    return (f"the run has seen no real {c}, so a real {c} can be flagged too: check that the "
            f"input is a {c}, not that it resembles the generated ones")


def image_warning(class_name: str, score: float | None = None, threshold: float | None = None,
                  reference: ReferenceSet | None = None) -> str:
    """The warning every surface (CLI, query API, Ground page) shows for an unfamiliar image:
    the flag, the reference it was measured against when known, the score and threshold when
    given, and the generated-only caveat."""
    text = f"this does not look like a {class_name} I know"
    if reference is not None:
        text += f" ({unlike(reference, images=True)})"
    if score is not None and threshold is not None:
        text += (f" (familiarity {score:.2f} > {threshold:.2f}, the threshold chosen on the "
                 f"run's dev renders)")
    note = caveat(reference)
    return f"{text}; {note}" if note else text


def shape_note(ref: ReferenceSet | None) -> str:
    """What the shape side's familiar % is measured against, for a study page or a table: the
    dev objects its threshold was chosen on, and the caveat for a generated-only run."""
    if ref is None or not ref.n_dev:
        return "Shape familiarity: reconstruction within the 99th percentile of the run's dev objects."
    c = ref.class_name
    text = (f"Shape familiarity is reconstruction within the 99th percentile of the run's "
            f"{ref.n_dev:,} {_kind(ref.dev)} dev {_plural(c, ref.n_dev)} ({unlike(ref)}).")
    note = caveat(ref)
    return f"{text} As a consequence, {note}." if note else text
