"""Study `real-frames`: the scene query on the shared real depth frames (issue 36.4).

    python -m evaluation --store STORE study real-frames [--shared ../shared] [--docs docs/studies]
        [--couch-run R] [--car-run R]

Two frames of ``../shared/real/depth``: the Kinect v2 sofa (intrinsics unknown: the query's
default, a Kinect's field of view, is used and said) and the KITTI street (its published
intrinsics). For each, ``evaluation.scenes.segment.find_candidates`` is run with both
clustering methods (connected components on the depth image, Open3D's DBSCAN), and every
candidate's box, size, mask IoU against each shared mask, and kept or set aside (and why) is
tabled. The Kinect's ``mask.png`` is hand-drawn and includes a thin strip of floor; it is
scored as drawn, and also without the pixels the segmentation put on the support planes (the
floor strip), both stated. The sofa's frame is then queried with sofa phrases through
``Grounder.rank_scene`` (a couch run), the street with car phrases (a car run, where the store
has one), and the pictures ``query --out`` draws are written under ``figures/``.

The segmentation's parameters are physical (tolerances in metres and degrees, the schema's
size ranges) and were chosen on synthetic frames (``evaluation.scenes.synthetic``), not on
these two: the project is checked on other real frames too.
"""
from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd

from evaluation.studies.common import check_docs_folder, docs_folder, markdown, study_command

FRAMES = {
    "kinect2_sofa": {"file": "depth.png", "class": "couch", "intrinsics": None,
                     "masks": {"sofa": "mask.png"},
                     "phrases": ["a bent corner couch that seats five, with arms",
                                 "a long plush sofa", "a straight armless loveseat"]},
    "kitti_000008": {"file": "depth_lidar_mm.png", "class": "car",
                     "intrinsics": (721.5377, 721.5377, 609.5593, 172.854), "masks": None,
                     "phrases": ["a long sleek car", "a boxy van", "a small compact car"]},
}
METHODS = ("components", "dbscan")


def _png(path: Path) -> np.ndarray:
    from PIL import Image
    with Image.open(path) as im:
        return np.asarray(im)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max(int((a | b).sum()), 1))


def load_frame(shared: Path, name: str):
    """(depth in metres, Intrinsics or None, {mask name: bool mask}) of a shared frame."""
    from dataset.core.errors import Refused
    from evaluation.scenes.segment import Intrinsics
    spec = FRAMES[name]
    folder = shared / "real" / "depth" / name
    if not (folder / spec["file"]).is_file():
        raise Refused(f"{folder / spec['file']}: not found (--shared names the folder holding "
                      f"real/depth)")
    depth = _png(folder / spec["file"]).astype(np.float32) / 1000.0
    masks = ({k: _png(folder / v) > 0 for k, v in spec["masks"].items()} if spec["masks"] else
             {p.stem.split("_")[1]: _png(p) > 0 for p in sorted(folder.glob("mask_car*.png"))})
    intr = Intrinsics(*spec["intrinsics"]) if spec["intrinsics"] else None
    return depth, intr, masks


def candidate_table(depth, intr, cls: str, masks: dict, method: str):
    """(table, candidates, seconds) of one frame by one clustering method."""
    from evaluation.scenes.segment import default_intrinsics, find_candidates
    t = time.process_time()     # one process's CPU time: the machine may be shared
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")     # the default intrinsics are stated on the page
        cands = find_candidates(depth, intr or default_intrinsics(depth.shape), cls,
                                method=method)
    seconds = time.process_time() - t
    rows = []
    for i, c in enumerate(cands):
        row = {"#": i, "box (r0, c0, r1, c1)": str(c.box),
               "size m": " x ".join(f"{v:.2f}" for v in c.size_m), "pixels": c.n_points}
        for k, m in masks.items():
            row[f"IoU {k}"] = f"{_iou(c.mask, m):.2f}"
        row["kept / set aside"] = "kept" if c.reason is None else f"set aside: {c.reason}"
        rows.append(row)
    return pd.DataFrame(rows), cands, seconds


def _best(cands, mask) -> tuple[int | None, float]:
    kept = [(i, _iou(c.mask, mask)) for i, c in enumerate(cands) if c.reason is None]
    return max(kept, key=lambda t: t[1]) if kept else (None, 0.0)


def _run_with(store, cls: str, given: str | None):
    """The run to query a class with: ``given``, or the latest run holding the class."""
    from training.runs import run_manifests
    if given:
        return given
    have = [m["run_id"] for m in run_manifests(store) if cls in m.get("classes", {})]
    return have[-1] if have else None


def query_rows(store, cls: str, run: str | None, depth, intr, phrases, masks):
    """(rows, first SceneResult or None, note): what the query answers to each phrase."""
    from evaluation.ground import Grounder, QueryError
    if store is None or run is None:
        return [], None, f"no run with a {cls} model in the store: the {cls} phrases are not answered"
    try:
        g = Grounder.load(store, run, cls)
    except QueryError as exc:
        return [], None, f"run {run}: {exc}"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        results = g.rank_scene(phrases, depth, intr)
    rows = []
    for r in results:
        best = r.best
        hit = ", ".join(f"{k} {_iou(r.candidates[best].mask, m):.2f}"
                        for k, m in masks.items() if _iou(r.candidates[best].mask, m) > 0.05) \
            if best is not None else ""
        ranked = "; ".join(
            f"#{i} {r.scores[i]:+.3f}" + ("" if r.familiarity[i] is None else
                                           f" (fam {r.familiarity[i]:.2f}"
                                           f"{', unfamiliar: set aside' if r.unfamiliar[i] else ''})")
            for i in r.order)
        rows.append({"phrase": r.text, "best": "none" if best is None else f"#{best}",
                     "best's IoU with": hit or "-", "ranking (score, familiarity)": ranked})
    return rows, results[0], f"run {g.run_id} ({g.familiarity_note})"


def main(argv: list[str] | None = None, store=None) -> int:
    from dataset.core.cli import command_parser
    from dataset.core.store import Store
    from evaluation.scenes.query import SceneResult, draw
    from evaluation.scenes.segment import default_intrinsics, support_planes
    p = command_parser("python -m evaluation study real-frames", __doc__.strip().split("\n")[0])
    p.add_argument("--shared", type=Path, default=Path("../shared"),
                   help="the shared data folder (with real/depth)")
    p.add_argument("--couch-run", default=None, help="run for the sofa phrases (default: the "
                                                     "latest with a couch model)")
    p.add_argument("--car-run", default=None, help="run for the car phrases (default: the "
                                                   "latest with a car model)")
    p.add_argument("--docs", type=docs_folder, default=None,
                   help="also write docs/studies/real-frames.md and its figures here")
    p.add_argument("--note", default=None, help="a line the page states first (e.g. where its "
                                                "runs come from)")
    args = p.parse_args(argv)
    import open3d  # noqa: F401  (imported before anything is timed)
    if store is None and args.store:
        store = Store(args.store)
    if args.docs is not None:
        check_docs_folder(args.docs, ["real-frames.md"])
    sections = [
        "Candidates found by `evaluation.scenes.segment.find_candidates` in the two shared real "
        "frames, and what `Grounder.rank_scene` answers (issue 36.4). Parameters are physical and "
        "were chosen on synthetic frames, not on these. Reproduce: `"
        + study_command("real-frames", argv) + "`. CPU seconds are one process's (the "
        "machine may be shared), with as many threads as Open3D takes.", ""]
    if args.note:
        sections[:0] = [args.note, ""]
    for name, spec in FRAMES.items():
        depth, intr, masks = load_frame(args.shared, name)
        h, w = depth.shape
        used = intr or default_intrinsics(depth.shape)
        sections += [f"## {name} ({w} x {h}, {spec['class']})", "",
                     ("Intrinsics: published, fx = fy = {:.4f}, cx = {:.4f}, cy = {:.4f}.".format(
                         used.fx, used.cx, used.cy) if intr else
                      f"Intrinsics unknown: the query's default, a Kinect's field of view "
                      f"(fx = fy = {used.fx:.0f} px for {w} px across, principal point at the "
                      f"centre); sizes in metres scale with the true focal length."), ""]
        summary, tables = [], {}
        for method in METHODS:
            table, cands, seconds = candidate_table(depth, intr, spec["class"], masks, method)
            tables[method] = (table, cands)
            row = {"method": method, "CPU seconds": f"{seconds:.2f}",
                   "kept": sum(c.reason is None for c in cands)}
            for k, m in masks.items():
                i, v = _best(cands, m)
                row[f"best kept IoU {k}"] = f"{v:.2f}" + (f" (#{i})" if i is not None else "")
            summary.append(row)
        sections += ["Both clustering methods (best kept candidate per shared mask):", "",
                     markdown(pd.DataFrame(summary)), ""]
        table, cands = tables["components"]
        if name == "kinect2_sofa":
            plane = support_planes(depth, used)
            m = masks["sofa"]
            strip = m & plane
            i, v = _best(cands, m)
            v2 = _iou(cands[i].mask, m & ~plane) if i is not None else 0.0
            sections += [f"The sofa's `mask.png` covers {int(m.sum())} pixels, of which "
                         f"{int(strip.sum())} ({strip.sum() / m.sum():.1%}) lie on the support "
                         f"planes the segmentation removed (the floor strip it includes, and any "
                         f"wall it touches). Against the mask as drawn the sofa's candidate #{i} "
                         f"has IoU **{v:.2f}**; without those pixels, **{v2:.2f}**.", ""]
        sections += ["Candidates (connected components, the default):", "", markdown(table), ""]
        run = _run_with(store, spec["class"], args.couch_run if spec["class"] == "couch"
                        else args.car_run) if store is not None else None
        rows, result, note = query_rows(store, spec["class"], run, depth, used,
                                        spec["phrases"], masks)
        sections += [f"The query ({note}):", "", markdown(pd.DataFrame(rows)) if rows else
                     "(not answered)", ""]
        if result is None:   # the picture of the candidates alone
            kept = [i for i, c in enumerate(cands) if c.reason is None]
            result = SceneResult("", cands, kept, [None] * len(cands), [None] * len(cands),
                                 [None] * len(cands), [False] * len(cands), None)
        if args.docs is not None:
            fig = f"figures/real-frames-{name}.png"
            (args.docs / "figures").mkdir(parents=True, exist_ok=True)
            draw(depth, result, args.docs / fig)
            sections += [f"![{name}: candidates outlined (green: the first phrase's choice; "
                         f"yellow: ranked; orange: unfamiliar, set aside; grey: set aside by "
                         f"size)]({fig})", ""]
    body = "\n".join(sections)
    print(body)
    if args.docs is not None:
        from evaluation.studies.common import write_page
        page = write_page(args.docs, "real-frames", "real-frames", "Real frames: scene candidates",
                          body, checked=True)
        print(f"wrote {page}", file=sys.stderr)
    return 0
