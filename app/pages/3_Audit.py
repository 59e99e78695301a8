"""Audit (curators): agreement, rating distributions, annotator quality, bans."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import altair as alt  # noqa: E402
import streamlit as st  # noqa: E402

from app import ui  # noqa: E402
from app.services import auditing  # noqa: E402
from dataset.core.schema import class_names  # noqa: E402

p, store = ui.page("Audit", curator=True)

flash = st.session_state.pop("audit_flash", None)
if flash:
    st.success(flash)

c1, c2 = st.columns(2)
cls = c1.selectbox("Class", ["(all)", *class_names()])
cls = None if cls == "(all)" else cls
include_banned = c2.checkbox("include banned annotators' ratings")
t = auditing.audit(store, p, cls, include_banned)

st.subheader("Agreement")
if t["agreement"].empty:
    st.info("no ratings yet")
else:
    st.dataframe(t["agreement"], hide_index=True)

st.subheader("Rating distributions")
# per class, its six questions in rows of three, each with the five levels: fits the width
for cls_name, panel in auditing.distribution_panels(t["distributions"]):
    st.markdown(f"**{cls_name}**")
    chart = (alt.Chart(panel).mark_bar()
             .encode(x=alt.X("value:O", title="rating (1-5)", scale=alt.Scale(
                         domain=list(auditing.LEVELS)), axis=alt.Axis(labelAngle=0)),
                     y=alt.Y("count:Q", title="ratings"),
                     tooltip=["question", "value", "answer", "count"])
             .properties(width=180, height=90)
             .facet(facet=alt.Facet("question:N", title=None, header=alt.Header(labelLimit=180),
                                    sort=list(dict.fromkeys(panel["question"]))), columns=3)
             .resolve_scale(y="independent"))
    st.altair_chart(chart)

st.subheader("Annotators")
q = t["annotators"]
if q.empty:
    st.info("no annotators with ratings yet")
else:
    only = st.checkbox("only flagged (straight-lining, too fast or low gold accuracy)")
    shown = q[q["straight_lining"] | q["too_fast"] | q["gold_flagged"]] if only else q
    st.caption("loo_r / loo_mae: correlation and mean absolute difference with the mean of the "
               "other annotators of the same object and attribute; gold_ratings / "
               "gold_accuracy / gold_mae: their ratings of gold questions (Curate), the share "
               "within the known answer's tolerance and the mean distance from it; gold_flagged: "
               f"accuracy under {auditing.GOLD_FLAG_BELOW:.0%} over at least "
               f"{auditing.GOLD_MIN_RATINGS} gold ratings, a reason to look, not a ban; "
               "straight_share: responses with one value everywhere; too_fast: median time on "
               "task under 10 s.")
    st.dataframe(shown, hide_index=True, height=260)

    st.markdown("**Gold accuracy** (annotators who rated gold questions, lowest first)")
    gold = auditing.gold_summary(q)
    if gold.empty:
        st.caption("no gold ratings yet: mark known answers on the Curate page")
    else:
        st.table(gold)

    st.subheader("Ban an annotator")
    st.caption("Their ratings and sentences stay in the store; snapshots created after the ban "
               "leave them out, and they can no longer submit.")
    candidates = q.loc[~q["banned"], "annotator_id"].tolist()
    with st.form("ban"):
        who = st.selectbox("Annotator", candidates, index=None)
        reason = st.text_input("Reason")
        if st.form_submit_button("Ban"):
            try:
                if who is None:
                    raise ValueError("choose an annotator to ban")
                auditing.ban(store, p, who, reason)
                st.session_state["audit_flash"] = f"banned {who}"
                st.rerun()
            except (ValueError, KeyError, PermissionError) as exc:
                st.error(str(exc))

st.subheader("Sentences")
s1, s2 = st.columns(2)
writer = s1.text_input("Annotator (worker id)", key="audit_writer").strip() or None
contains = s2.text_input("Containing", key="audit_contains")
texts = auditing.sentences(store, p, cls, writer, contains)
st.caption(f"{len(texts)} sentences, newest first (at most {auditing.MAX_SENTENCES})")
st.dataframe(texts, hide_index=True, height=260,
             column_config={"text": st.column_config.TextColumn("text", width="large")})
