"""Paper-style tables from the result tables, and a Markdown report with figures.

    python -m evaluation report --run latest [--compare RUN] [--out DIR]

Table II (retrieval): top-1 / top-2 among three with 95% Wilson intervals, per class, model
and condition. Table I (attributes): F1 per attribute from depth and from language. The report
adds matplotlib figures: retrieval by condition and model with error bars, attribute F1 bars,
and example predictions as in the paper's Figure 2.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from training.config import CONDITION_NAMES

CONDITIONS = tuple(CONDITION_NAMES.values())
# The paper's Table I, attributes in the schema's order (for comparison only).
PAPER_F1 = {"couch": (.87, .87, .80, .64, .83, .67), "car": (.81, .83, .83, .91, .77, .83),
            "airplane": (.88, .91, .94, .93, .73, .88)}
PAPER_TOP1 = {"couch": (60.6, 58.6, 57.6), "car": (74.6, 73.5, 72.2),
              "airplane": (66.7, 67.0, 68.3)}


def _pct(row) -> str:
    if row is None or np.isnan(row["value"]):
        return ""
    if np.isnan(row["ci_low"]) or row["ci_low"] == row["ci_high"]:
        return f"{100 * row['value']:.1f}"
    return f"{100 * row['value']:.1f} [{100 * row['ci_low']:.1f}, {100 * row['ci_high']:.1f}]"


def model_order(models) -> list[str]:
    """Grounding variants first (paper recipe first), then their switches, then baselines."""
    def key(m):
        rank = (0 if m.startswith("joint:") and "+" not in m else 1 if m.startswith("joint:")
                else 2 if m == "monolithic" else 3 if m == "attribute-only"
                else 4 if m.startswith("yardstick") else 5 if m == "human" else 6)
        return rank
    return sorted(models, key=key)


def retrieval_table(metrics: pd.DataFrame, k: int = 1) -> pd.DataFrame:
    """Rows (class, model), one column per condition: top-k in percent with its interval."""
    m = metrics[metrics["metric"] == f"top{k}"]
    if m.empty:
        return pd.DataFrame()
    out = []
    for cls in sorted(m["class"].unique()):
        mc = m[m["class"] == cls]
        for model in model_order(list(dict.fromkeys(mc["model"]))):
            row = {"class": cls, "model": model}
            for cond in CONDITIONS:
                hit = mc[(mc["model"] == model) & (mc["condition"] == cond)]
                row[cond] = _pct(hit.iloc[0]) if len(hit) else ""
            row["n (trials)"] = int(mc[mc["model"] == model]["n"].max())
            out.append(row)
    return pd.DataFrame(out)


def attribute_table(metrics: pd.DataFrame, model: str | None = None,
                    condition: str | None = None) -> pd.DataFrame:
    """Table I: F1 per attribute (rows in schema order) from depth and from language, weighted
    over both labels and of the positive class, next to the paper's F1 from depth."""
    m = metrics[metrics["metric"].str.startswith("f1_")]
    if m.empty:
        return pd.DataFrame()
    model = model or model_order(m["model"].unique())[0]
    if condition is None:
        have = set(m["condition"])
        condition = next(c for c in ("partial-view", "full-view", "view-transfer") if c in have)
    m = m[(m["model"] == model) & (m["condition"] == condition)]
    rows = []
    for cls in sorted(m["class"].unique()):
        mc = m[m["class"] == cls]
        attrs = list(dict.fromkeys(mc["attribute"]))
        for i, attr in enumerate(attrs):
            ma = mc[mc["attribute"] == attr].set_index("metric")["value"]
            row = {"class": cls, "attribute": attr}
            for source in ("depth", "language"):
                for kind, label in (("f1_weighted", "weighted"), ("f1_positive", "positive")):
                    row[f"{source} {label}"] = round(float(ma.get(f"{kind}:{source}", np.nan)), 2)
            row["paper (depth)"] = PAPER_F1[cls][i] if cls in PAPER_F1 and i < 6 else np.nan
            rows.append(row)
    t = pd.DataFrame(rows)
    t.attrs["title"] = f"{model}, {condition}"
    return t


def object_table(metrics: pd.DataFrame) -> pd.DataFrame:
    m = metrics[metrics["metric"].isin(["explained_variance_test", "iou"]) &
                ~metrics["condition"].str.contains(":")]
    if m.empty:
        return pd.DataFrame()
    rows = []
    for cls in sorted(m["class"].unique()):
        mc = m[m["class"] == cls].set_index(["condition", "model", "metric"])["value"]
        get = lambda *k: f"{mc.get(k, np.nan):.3f}"  # noqa: E731
        rows.append({"class": cls, "EV test": get("subspace", "beo", "explained_variance_test"),
                     "full-view IoU": get("full-view", "beo", "iou"),
                     "partial HBEONet / NN": f"{get('partial-view', 'hbeonet', 'iou')} / "
                                             f"{get('partial-view', 'nearest-neighbour', 'iou')}",
                     "transfer HBEONet / NN": f"{get('view-transfer', 'hbeonet', 'iou')} / "
                                              f"{get('view-transfer', 'nearest-neighbour', 'iou')}"})
    return pd.DataFrame(rows)


def question_table(metrics: pd.DataFrame) -> pd.DataFrame:
    m = metrics[metrics["metric"].isin(["top1", "top1_after_question", "question_rate"]) &
                metrics["model"].str.startswith("joint:") & ~metrics["model"].str.contains(r"\+")]
    if m.empty:
        return pd.DataFrame()
    p = m.pivot_table(index=["class", "condition", "model"], columns="metric", values="value")
    p = p.dropna(subset=["top1_after_question"]) * 100
    return p.reset_index().rename(columns={"top1": "top-1", "top1_after_question":
                                           "top-1 after one question",
                                           "question_rate": "asked (%)"}).round(1)


def scene_table(metrics: pd.DataFrame) -> pd.DataFrame:
    """The scene conditions (``evaluation.scenes.protocol``): per class, layout (one row group
    per scene condition, the default first) and grounding model, top-1 with the three
    candidates in one segmented frame beside the same model's per-image top-1 on the same
    trials, and the segmentation's recall and share of trials lost."""
    from evaluation.scenes.protocol import layout_label, scene_groups
    rows = []
    for cls, cond, mc in scene_groups(metrics):
        seg = mc[mc["model"] == "segmentation"].set_index("metric")
        got = lambda k: 100 * float(seg.loc[k, "value"]) if k in seg.index else np.nan  # noqa: E731,B023
        for model in model_order([x for x in dict.fromkeys(mc["model"]) if x != "segmentation"]):
            mm = mc[mc["model"] == model].set_index("metric")
            if "top1" not in mm.index:
                continue
            image = mm.loc["top1_per_image"] if "top1_per_image" in mm.index else None
            diff = "" if image is None else \
                f"{100 * (mm.loc['top1', 'value'] - image['value']):+.1f}"
            rows.append({"class": cls, "layout": layout_label(cond), "model": model,
                         "scene top-1": _pct(mm.loc["top1"]),
                         "per-image top-1, same trials": _pct(image), "scene - image": diff,
                         "segmentation recall": f"{got('recall'):.1f}",
                         "trials lost to segmentation": f"{got('lost_to_segmentation'):.1f}",
                         "mean occlusion": f"{got('occlusion'):.1f}",
                         "n (trials)": int(mm.loc["top1", "n"])})
    return pd.DataFrame(rows)


def stage_table(run: pd.Series) -> pd.DataFrame:
    stages = json.loads(run["stages"]) if isinstance(run.get("stages"), str) else {}
    rows = [{"class": c, "stage": n, "seconds": s["seconds"],
             "this run": "reused" if s["reused"] else "trained"}
            for c, st in stages.items() for n, s in st.items()]
    return pd.DataFrame(rows)


def _block(title: str, table: pd.DataFrame) -> str:
    if table.empty:
        return ""
    return f"\n{title}\n{table.to_string(index=False)}\n"


def text_report(metrics: pd.DataFrame, run: pd.Series) -> str:
    parts = [f"run {run['run_id']} on snapshot {run['snapshot']} "
             f"(code {run['code_version']}, {run['wall_seconds']:.0f}s)"]
    parts.append(_block("Stages (wall seconds)", stage_table(run)))
    parts.append(_block("Object side: explained variance and voxel IoU", object_table(metrics)))
    parts.append(_block("Retrieval among 3, top-1 % [95% CI] (paper's Table II)",
                        retrieval_table(metrics, 1)))
    parts.append(_block("Retrieval among 3, top-2 % [95% CI]", retrieval_table(metrics, 2)))
    parts.append(_block("Scenes: the three candidates in one depth frame, segmented (%)",
                        scene_table(metrics)))
    t = attribute_table(metrics)
    parts.append(_block(f"Attribute F1 (paper's Table I): {t.attrs.get('title', '')}", t))
    parts.append(_block("One clarifying question when the top two are close",
                        question_table(metrics)))
    return "\n".join(p for p in parts if p)


# ----------------------------------------------------------------------------- Markdown + figures

def report_dir(store, run_id: str) -> Path:
    from training.runs import reports_dir
    return reports_dir(store, run_id)


def compare_table(a: pd.DataFrame, b: pd.DataFrame, run_a: str, run_b: str) -> pd.DataFrame:
    """Top-1 of two runs side by side, per class, condition and model, with the difference."""
    def top1(m):
        m = m[m["metric"] == "top1"]
        return m.set_index(["class", "condition", "model"])["value"] * 100
    names = (f"A {run_a[:8]}", f"B {run_b[:8]}")
    both = pd.concat({names[0]: top1(a), names[1]: top1(b)}, axis=1).dropna(how="all")
    both["B - A"] = both[names[1]] - both[names[0]]
    return both.round(1).reset_index()


def _figure_retrieval(metrics: pd.DataFrame, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    m = metrics[metrics["metric"] == "top1"]
    classes = sorted(m["class"].unique())
    models = [x for x in model_order(m["model"].unique()) if x != "chance"]
    fig, axes = plt.subplots(1, len(classes), figsize=(5.5 * len(classes), 4.2), squeeze=False)
    width = 0.8 / max(len(models), 1)
    for ax, cls in zip(axes[0], classes):
        mc = m[m["class"] == cls]
        for i, model in enumerate(models):
            vals, lows, highs = [], [], []
            for cond in CONDITIONS:
                hit = mc[(mc["model"] == model) & (mc["condition"] == cond)]
                v = hit.iloc[0] if len(hit) else None
                vals.append(100 * v["value"] if v is not None else np.nan)
                lows.append(100 * (v["value"] - v["ci_low"]) if v is not None else 0)
                highs.append(100 * (v["ci_high"] - v["value"]) if v is not None else 0)
            x = np.arange(len(CONDITIONS)) + (i - len(models) / 2 + 0.5) * width
            ax.bar(x, vals, width, yerr=[lows, highs], capsize=2, label=model)
        ax.axhline(100 / 3, color="k", ls="--", lw=1, label="chance")
        ax.set_xticks(range(len(CONDITIONS)), CONDITIONS)
        ax.set_title(cls)
        ax.set_ylabel("top-1 among 3 (%)")
        ax.set_ylim(0, 100)
    axes[0][-1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _figure_attributes(table: pd.DataFrame, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    classes = list(dict.fromkeys(table["class"]))
    fig, axes = plt.subplots(1, len(classes), figsize=(5.5 * len(classes), 4.2), squeeze=False)
    for ax, cls in zip(axes[0], classes):
        t = table[table["class"] == cls]
        x = np.arange(len(t))
        ax.bar(x - 0.2, t["depth weighted"], 0.4, label="from depth")
        ax.bar(x + 0.2, t["language weighted"], 0.4, label="from language")
        ax.plot(x, t["paper (depth)"], "k_", ms=18, mew=2, label="paper (depth)")
        ax.set_xticks(x, t["attribute"], rotation=30, ha="right", fontsize=8)
        ax.set_ylim(0, 1)
        ax.set_title(f"{cls}: weighted F1")
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _figure_examples(run, snap, cls: str, path, n: int = 3) -> bool:
    """The paper's Figure 2: input depth, true voxels, back-projected voxels, attributes."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from training.data import load_class
    from training.runs import HBEONET, joint_stage
    if not run.has(cls, HBEONET) or not run.has(cls, joint_stage("partial",
                                                                 run.config.joint.variants[0])):
        return False
    data = load_class(snap, cls)
    beo, pred = run.beo(cls), run.predictions(cls)
    model = run.grounding(cls, "partial")
    stats = snap.table("object_stats")
    means = stats[stats["class"] == cls].pivot(index="object_id", columns="attribute",
                                               values="mean")
    test = data.objects_in("test")[:n]
    fig = plt.figure(figsize=(12, 3.4 * len(test)))
    for r, o in enumerate(test):
        view = int(np.flatnonzero(data.view_object == o)[0])
        recon = beo.inverse_transform(pred[view:view + 1])[0].reshape(data.voxels[o].shape) > 0.5
        _, p = model.embed_objects(pred[view:view + 1])
        ax = fig.add_subplot(len(test), 4, 4 * r + 1)
        ax.imshow(np.where(data.depth[view] > 0, data.depth[view].astype(np.float32), np.nan),
                  cmap="viridis")
        ax.set_title(f"input depth ({data.view_label[view]})", fontsize=9)
        ax.axis("off")
        for c, (grid, title) in enumerate(((data.voxels[o], "true voxels"),
                                           (recon, "HBEONet back-projection"))):
            ax = fig.add_subplot(len(test), 4, 4 * r + 2 + c, projection="3d")
            _draw_voxels(ax, _pool(grid, 2), "tab:blue" if c == 0 else "tab:orange")
            ax.view_init(elev=20, azim=-60)
            ax.set_axis_off()
            ax.set_title(title, fontsize=9)
        ax = fig.add_subplot(len(test), 4, 4 * r + 4)
        ax.axis("off")
        lines = [f"{'attribute':22s} pred  human"]
        for a, name in enumerate(data.attributes):
            human = means.loc[data.object_ids[o], name] if data.object_ids[o] in means.index else np.nan
            lines.append(f"{name:22s} {p[0, a]:.2f}  {human:.1f}")
        ax.text(0, 1, "\n".join(lines), family="monospace", fontsize=8, va="top")
        ax.set_title("P(last label) vs mean rating (1-5)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def _voxel_faces(grid: np.ndarray) -> np.ndarray:
    """(F, 4, 3) corners of every face between a filled voxel and an empty one (or the grid's
    edge), wound as ``Axes3D.voxels`` winds them (outward normals, so the shading matches)."""
    square = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=np.intp)
    filled = np.pad(np.asarray(grid, bool), 1)
    inside = np.argwhere(filled) - 1                  # voxel indices in the unpadded grid
    faces = []
    permute = np.eye(3, dtype=np.intp)
    for _ in range(3):                                # the YZ, ZX and XY orientations
        axis = int(np.flatnonzero(permute[:, 2])[0])  # the axis the face is perpendicular to
        step = np.eye(3, dtype=np.intp)[axis]
        pos = square @ permute.T
        for sign, corners, base in ((1, pos, step), (-1, pos[::-1], 0 * step)):
            n = inside + 1 + sign * step
            open_ = ~filled[n[:, 0], n[:, 1], n[:, 2]]
            faces.append(inside[open_][:, None, :] + base + corners[None])
        permute = np.roll(permute, 1, axis=0)
    return np.concatenate(faces).astype(float)


def _draw_voxels(ax, grid: np.ndarray, color: str) -> None:
    """``ax.voxels(grid, facecolors=color, edgecolor="none")`` as one shaded collection of the
    exposed faces: the same picture (each face depth-sorted on its own) in a fraction of the
    time; ``Axes3D.voxels`` builds one collection per voxel, seconds per 16³ grid."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection
    ax.add_collection3d(Poly3DCollection(_voxel_faces(grid), facecolors=color, edgecolor="none",
                                         shade=True))
    ax.auto_scale_xyz(*([0, n] for n in grid.shape))


def _pool(grid: np.ndarray, k: int) -> np.ndarray:
    r = grid.shape[0] // k
    return grid[:r * k, :r * k, :r * k].reshape(r, k, r, k, r, k).any(axis=(1, 3, 5))


def write_report(store, run_id: str, compare: str | None = None, examples: bool = True) -> Path:
    """STORE/reports/runs/<run>/report.md with its PNG figures; returns the Markdown path."""
    from dataset import snapshot as snapshots
    from evaluation import results
    from training.runs import open_run
    metrics = results.read(store, "metrics", run_id)
    run = results.read(store, "runs", run_id).iloc[0]
    out = report_dir(store, run_id)
    out.mkdir(parents=True, exist_ok=True)
    md = [f"# Run {run_id}", "",
          f"Snapshot `{run['snapshot']}`, code `{run['code_version']}`, started {run['started']}, "
          f"{run['wall_seconds']:.0f} s.", "",
          "## Retrieval among three (top-1 %, 95% Wilson interval)", "",
          retrieval_table(metrics, 1).to_markdown(index=False), "",
          "## Top-2 %", "", retrieval_table(metrics, 2).to_markdown(index=False), "",
          "![retrieval](retrieval.png)", ""]
    _figure_retrieval(metrics, out / "retrieval.png")
    attrs = attribute_table(metrics)
    if not attrs.empty:
        _figure_attributes(attrs, out / "attributes.png")
        md += [f"## Attribute F1 ({attrs.attrs['title']})", "", attrs.to_markdown(index=False), "",
               "![attributes](attributes.png)", ""]
    obj = object_table(metrics)
    if not obj.empty:
        md += ["## Object side: explained variance and voxel IoU", "", obj.to_markdown(index=False), ""]
    q = question_table(metrics)
    if not q.empty:
        md += ["## One clarifying question", "", q.to_markdown(index=False), ""]
    if examples:
        trained = open_run(store, run_id)
        snap = snapshots.load(run["snapshot"], store)
        for cls in sorted(trained.classes):
            if _figure_examples(trained, snap, cls, out / f"examples_{cls}.png"):
                md += [f"## Examples: {cls} (as the paper's Figure 2)", "",
                       f"![{cls} examples](examples_{cls}.png)", ""]
    if compare:
        other = results.resolve_run(store, compare)
        md += [f"## Compared with run {other}", "",
               compare_table(results.read(store, "metrics", other), metrics, other, run_id)
               .to_markdown(index=False), ""]
    path = out / "report.md"
    path.write_text("\n".join(md))
    return path
