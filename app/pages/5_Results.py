"""Results: runs and metrics from the result tables, run reports, and a read-only SQL box."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import altair as alt  # noqa: E402
import streamlit as st  # noqa: E402

from app import ui  # noqa: E402
from app.services import console, results  # noqa: E402

p, store = ui.page("Results")

runs = results.results_table(store, "runs")
metrics = results.results_table(store, "metrics")
st.subheader("Runs")
if runs is None:
    st.info("no run has published results yet (results.runs)")
else:
    st.dataframe(runs, hide_index=True)

st.subheader("Metrics")
if metrics is None or metrics.empty:
    st.info("no metrics published yet (results.metrics)")
else:
    c1, c2, c3 = st.columns(3)
    cls = c1.selectbox("Class", sorted(metrics["class"].dropna().unique()))
    names = sorted(metrics["metric"].dropna().unique())
    name = c2.selectbox("Metric", names, index=results.default_metric(names))
    run_ids = sorted(metrics["run_id"].dropna().unique())
    run = c3.selectbox("Run", run_ids, index=len(run_ids) - 1)
    m = metrics[(metrics["class"] == cls) & (metrics["metric"] == name) & (metrics["run_id"] == run)]
    if "attribute" in m:  # per-attribute metrics: one attribute at a time
        attrs = sorted(m["attribute"].dropna().unique())
        if attrs:
            attr = st.selectbox("Attribute", attrs)
            m = m[m["attribute"] == attr]
        else:
            m = m[m["attribute"].isna()]
    if m.empty:
        st.caption("no rows for this choice")
    else:
        base = alt.Chart(m).encode(x=alt.X("model:N", title=None),
                                   color=alt.Color("model:N", legend=None))
        bars = base.mark_bar().encode(y=alt.Y("value:Q", title=name),
                                      tooltip=["model", "condition", "value", "ci_low", "ci_high",
                                               "n"])
        err = base.mark_errorbar(color="black").encode(y="ci_low:Q", y2="ci_high:Q")
        st.altair_chart((bars + err).properties(width=160, height=220)
                        .facet(column=alt.Column("condition:N", title=None)))
        st.dataframe(m, hide_index=True)

st.subheader("Reports")
reports = results.run_reports(store)
if not reports:
    st.info("no run reports yet (STORE/reports/runs/<run_id>/report.md)")
else:
    rid = st.selectbox("Report of run", list(reports)[::-1])
    for kind, part in results.report_parts(reports[rid]):
        if kind == "image":
            st.image(str(part), caption=part.name)
        else:
            st.markdown(part)

st.subheader("SQL")
if not p.is_curator:
    st.caption("The SQL console is for curators (it can read every annotator's work).")
else:
    st.caption("Read-only: the same guard as `python -m dataset sql`; snapshot tables are "
               "`<version>.<table>`, results `results.<table>`.")
    with st.form("sql"):
        sql = st.text_area("Query", value="SELECT class, status, count(*) AS n FROM objects "
                                          "GROUP BY ALL ORDER BY ALL")
        run_it = st.form_submit_button("Run")
    if run_it:
        try:
            df, total = console.run_query(store, sql)
            st.caption(f"{total} rows" + (f" (first {len(df)} shown)" if total > len(df) else ""))
            st.dataframe(df, hide_index=True)
        except Exception as exc:  # refused statements and DuckDB errors alike, as text
            st.error(f"{type(exc).__name__}: {exc}")
