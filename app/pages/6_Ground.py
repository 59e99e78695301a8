"""Ground: a phrase against objects of the test split (or uploaded depth images), ranked."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import streamlit as st  # noqa: E402

from app import ui  # noqa: E402
from app.services import grounding, media  # noqa: E402

p, store = ui.page("Ground", "Ground a phrase")

runs = grounding.grounding_runs(store)
if runs is None:
    st.info(grounding.NO_RUN)
    st.stop()
c1, c2 = st.columns(2)
run_id = c1.selectbox("Run", runs["run_id"].tolist())
run = runs[runs["run_id"] == run_id].iloc[0]
cls = c2.selectbox("Class", grounding.run_classes(store, run_id))
try:
    grounder = grounding.cached_grounder(store, run_id, cls)
except LookupError as exc:
    st.info(str(exc))
    st.stop()
except Exception as exc:  # a run that cannot be loaded is reported, not a traceback
    st.error(f"cannot load run {run_id} for {cls}: {type(exc).__name__}: {exc}")
    st.stop()

phrase = st.text_input("Phrase", placeholder="a long couch with no arms")
source = st.radio("Candidates", ["objects from the test split", "uploaded depth images",
                                "one scene frame"], horizontal=True)
if source == "one scene frame":  # the frame's own objects are the candidates (issue 36.2)
    frame = st.file_uploader("Scene frame", help=grounding.SCENE_FORMATS)
    fx = st.number_input("Focal length fx in pixels (0: a Kinect's field of view)",
                         min_value=0.0, max_value=100000.0, value=0.0)
    st.caption(f"The frame: {grounding.SCENE_FORMATS}.")
    if st.button("Rank", type="primary", disabled=not (phrase.strip() and frame is not None)):
        try:
            with st.spinner("finding the objects in the frame and ranking them…"):
                depth_m = grounding.read_scene_upload(frame.name, frame.getvalue())
                scene, picture, note = grounding.rank_scene_upload(grounder, phrase.strip(),
                                                                   depth_m, fx or None)
        except ValueError as exc:  # the query's QueryError: unreadable, no candidate, ...
            st.error(str(exc))
            st.stop()
        if note:
            st.caption(note)
        st.image(picture, caption=grounding.SCENE_LEGEND.format(cls=cls), width=640)
        if scene.question:
            st.info(f"The model asks: {scene.question}")
        if scene.warning:
            st.warning(scene.warning)
        if scene.best is None:
            st.warning(f"No candidate looks like a {cls} the run knows: none is chosen.")
        for rank, i in enumerate(scene.order, 1):
            c = scene.candidates[i]
            best = " — best match" if i == scene.best else ""
            aside = " (unfamiliar, set aside)" if scene.unfamiliar[i] else ""
            st.markdown(f"**{rank}. candidate {i}** box {c.box}, "
                        f"{' x '.join(f'{v:.2f}' for v in c.size_m)} m (longest side "
                        f"{c.scale_m:.2f} m), score "
                        f"{scene.scores[i]:.3f}{aside}{best}")
            st.caption(", ".join(f"{a} {v:.2f}" for a, v in sorted(
                scene.attributes[i].items(), key=lambda kv: -kv[1])))
        others = len(scene.candidates) - len(scene.ranked)
        if others:
            st.caption(f"{others} more cluster{'s' if others != 1 else ''} set aside by size "
                       f"(not a {cls}'s)")
    st.stop()
names, depths, previews, object_masks = [], [], [], []
if source.startswith("objects"):
    version = str(run.get("snapshot", ""))
    try:
        pool = grounding.split_objects(store, version, cls)
    except Exception as exc:
        st.error(f"snapshot {version!r} of run {run_id}: {exc}")
        st.stop()
    chosen = st.multiselect("Objects", pool, default=pool[:3],
                            max_selections=grounding.max_candidates())
    view = st.number_input("view index", min_value=0, value=0, step=1)
    for oid in chosen:
        names.append(oid)
        depths.append(grounding.object_depth(store, version, oid, int(view)))
        previews.append(media.turntable(store, oid))
        object_masks.append(None)
else:
    # no type filter: Streamlit's own refusal is a red chip without text; ours names the file
    files = list(st.file_uploader("Depth images", accept_multiple_files=True,
                                  help=f"each {grounding.UPLOAD_FORMATS}") or [])
    mask_files = list(st.file_uploader("Masks (optional)", accept_multiple_files=True,
                                       help=grounding.MASK_FORMATS) or [])
    st.caption(f"Each depth image: {grounding.UPLOAD_FORMATS}. A mask, which picks the object "
               f"out of a frame of a whole room: {grounding.MASK_FORMATS}.")
    refusal = grounding.too_many_uploads(max(len(files), len(mask_files)))
    if refusal:   # refused before any upload is read or converted
        st.error(refusal)
        files, mask_files = [], []
    for f in [f for f in files if grounding.is_mask_png(f.getvalue())]:
        st.info(f"{f.name[:120]}: an 8-bit or 1-bit PNG, so taken as a mask (nonzero = the "
                f"object), not as depth")
        files.remove(f)
        mask_files.append(f)
    uploads = [(f.name, f.getvalue()) for f in files]
    masks = [(f.name, f.getvalue()) for f in mask_files]
    repeats = grounding.duplicate_uploads(uploads)
    mask_repeats = grounding.duplicate_uploads(masks)
    for note in [*repeats.values(), *mask_repeats.values()]:
        st.info(note)
    uploads = [u for i, u in enumerate(uploads) if i not in repeats]
    masks = [m for j, m in enumerate(masks) if j not in mask_repeats]
    pairs, unmatched = grounding.pair_masks([u[0] for u in uploads], [m[0] for m in masks])
    for note in unmatched:
        st.warning(note)
    for i, j in pairs if uploads else []:
        try:
            d, m = grounding.read_upload(*uploads[i], masks[j] if j is not None else None)
        except ValueError as exc:
            st.error(str(exc))
            continue
        names.append(uploads[i][0] if j is None else f"{uploads[i][0]} [mask {masks[j][0]}]")
        depths.append(d)
        object_masks.append(m)
        previews.append(None)

if st.button("Rank", type="primary", disabled=not (phrase.strip() and depths)):
    try:
        result = grounder.rank(phrase.strip(), depths, object_masks)
    except ValueError as exc:  # the query API's QueryError: a bad image, mask or phrase
        st.error(grounding.name_images(str(exc), names))
        st.stop()
    if result.question:
        st.info(f"The model asks: {result.question}")
    for line in grounding.familiarity_warnings(result, names, cls):
        st.warning(line)
    if result.familiarity is None:
        st.caption(grounder.familiarity_note)
    order = sorted(range(len(names)), key=lambda i: -float(result.scores[i]))
    for rank, i in enumerate(order, 1):
        c_img, c_txt = st.columns([1, 2])
        with c_img:
            if previews[i] is not None:
                ui.turntable(previews[i], width=180)
            else:
                st.image(grounding.depth_preview(depths[i]), width=180)
        with c_txt:
            best = " — best match" if i == int(result.best) else ""
            st.markdown(f"**{rank}. {names[i]}** score {float(result.scores[i]):.3f}{best}")
            attrs = sorted(result.attributes[i].items(), key=lambda kv: -kv[1])
            fam = "" if result.familiarity is None else f" · familiarity {result.familiarity[i]:.2f}"
            st.caption(", ".join(f"{a} {v:.2f}" for a, v in attrs) + fam)
