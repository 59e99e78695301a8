"""The attribute schema as data: six rated attributes per class, read from attributes.json.

A new class is a new entry in the JSON file, not new code. Value 1 is the first label and 5 the
last; a binarized label of 1 means "toward the last label" (mean rating > 3).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

SCHEMA_FILE = "attributes.json"


@dataclass(frozen=True)
class Attribute:
    column: str
    name: str
    question: str
    kind: str
    labels: tuple[str, ...]


@dataclass(frozen=True)
class ObjectClass:
    name: str
    shapenet_synset: str
    shapenet_name: str
    amt_file_prefix: str
    attributes: tuple[Attribute, ...]
    #: (min, max) metres of the longest side a view of one object of the class can show
    #: (attributes.json ``size_m``; its ``_about_size_m`` says why); None where not stated
    size_m: tuple[float, float] | None = None

    @property
    def attribute_names(self) -> list[str]:
        return [a.name for a in self.attributes]

    def attribute(self, name_or_column: str) -> Attribute:
        for a in self.attributes:
            if name_or_column in (a.name, a.column):
                return a
        raise KeyError(f"class {self.name!r} has no attribute {name_or_column!r}; "
                       f"expected one of {self.attribute_names}")


@lru_cache(maxsize=1)
def load_schema() -> dict[str, ObjectClass]:
    raw = json.loads(resources.files("dataset.core").joinpath(SCHEMA_FILE).read_text())
    classes = {}
    for name, c in raw["classes"].items():
        attrs = tuple(
            Attribute(a["column"], a["name"], a["question"], a["kind"], tuple(a["labels"]))
            for a in c["attributes"]
        )
        if len(attrs) != 6 or any(len(a.labels) != 5 for a in attrs):
            raise ValueError(f"{SCHEMA_FILE}: class {name!r} must have 6 attributes of 5 labels each")
        size = c.get("size_m")
        if size is not None and not (len(size) == 2 and 0 < size[0] < size[1]):
            raise ValueError(f"{SCHEMA_FILE}: class {name!r}: size_m must be [min, max] metres "
                             f"with 0 < min < max, got {size!r}")
        classes[name] = ObjectClass(name, c["shapenet_synset"], c["shapenet_name"],
                                    c["amt_file_prefix"], attrs,
                                    None if size is None else (float(size[0]), float(size[1])))
    return classes


def get_class(name: str) -> ObjectClass:
    schema = load_schema()
    if name not in schema:
        raise KeyError(f"unknown class {name!r}; expected one of {sorted(schema)}")
    return schema[name]


def attribute_order() -> dict[str, list[str]]:
    """Each class's attribute names in the schema's order (the order every table reports)."""
    return {name: c.attribute_names for name, c in load_schema().items()}


def class_names() -> list[str]:
    return list(load_schema())


def class_for_prefix(prefix: str) -> ObjectClass | None:
    return next((c for c in load_schema().values() if c.amt_file_prefix == prefix), None)


def class_for_synset(synset: str) -> ObjectClass | None:
    return next((c for c in load_schema().values() if c.shapenet_synset == synset), None)
