"""Results: the published result tables and the runs' Markdown reports."""
from __future__ import annotations

import re
from pathlib import Path

import pandas as pd

from app.services.common import released
from dataset.core.store import Store


def results_table(store: Store, name: str) -> pd.DataFrame | None:
    """`results.<name>` (`evaluation.results.published`), or None if unpublished."""
    from evaluation.results import published
    with released(store):
        return published(store, name)


def default_metric(names: list[str]) -> int:
    """Index of the metric a chart opens on: the retrieval top-1 (under whichever name
    ``evaluation.human.TOP1_METRICS`` lists first), not the alphabetically first name (which
    was "accuracy:depth, ci_low"); 0 when no top-1 was published."""
    from evaluation.human import TOP1_METRICS
    for want in TOP1_METRICS:
        if want in names:
            return names.index(want)
    return 0


def run_reports(store: Store) -> dict[str, Path]:
    """run_id → report.md for every run that published a report."""
    from training.runs import reports_dir
    root = reports_dir(store)
    if not root.is_dir():
        return {}
    return {p.parent.name: p for p in sorted(root.glob("*/report.md"))}


IMAGE_RE = re.compile(r"!\[([^\]]*)\]\(([^)\s]+)\)")


def report_parts(report: Path) -> list[tuple[str, str | Path]]:
    """The report as ("markdown", text) and ("image", path) parts, in order.

    Streamlit's Markdown cannot load a relative image, so each `![..](x.png)` becomes an image
    part; only files inside the report's own folder are shown (no `../` escapes).
    """
    text = report.read_text(encoding="utf-8", errors="replace")
    base = report.parent.resolve()
    parts: list[tuple[str, str | Path]] = []
    pos = 0
    for m in IMAGE_RE.finditer(text):
        parts.append(("markdown", text[pos:m.start()]))
        target = (base / m.group(2)).resolve()
        if target.is_relative_to(base) and target.is_file() and \
                target.suffix.lower() in (".png", ".jpg", ".jpeg", ".gif", ".svg"):
            parts.append(("image", target))
        else:
            parts.append(("markdown", f"*(image {m.group(2)!r} not available)*"))
        pos = m.end()
    parts.append(("markdown", text[pos:]))
    return [(k, v) for k, v in parts if k == "image" or str(v).strip()]
