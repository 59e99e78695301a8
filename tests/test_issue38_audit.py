"""Issue 38.3: Audit's rating chart draws each class's own six questions at the five real
rating levels, three panels a row, instead of 18 mostly empty columns clipped at the right."""
from __future__ import annotations

import json

import pandas as pd
from streamlit.testing.v1 import AppTest

from app import services
from app.services import auditing
from conftest import APP_CURATOR, REPO
from dataset.core.schema import get_class


def test_panels_hold_each_classes_own_questions_at_the_five_levels():
    dist = pd.DataFrame({"class": ["couch", "couch", "car"], "attribute": ["arms", "arms", "fast_slow"],
                         "value": [1, 5, 3], "count": [4, 2, 7]})
    panels = dict(auditing.distribution_panels(dist))
    assert list(panels) == ["couch", "car"]                    # no airplane: it has no ratings
    couch = panels["couch"]
    assert list(dict.fromkeys(couch["attribute"])) == get_class("couch").attribute_names
    assert len(couch) == 6 * 5 and set(couch["value"]) == {1, 2, 3, 4, 5}
    arms = couch[couch["attribute"] == "arms"].set_index("value")
    assert arms["count"].tolist() == [4, 0, 0, 0, 2]
    assert arms.loc[5, "answer"] == get_class("couch").attribute("arms").labels[4]
    assert set(panels["car"]["attribute"]) == set(get_class("car").attribute_names)


def test_the_audit_page_draws_one_chart_per_class_three_panels_a_row(app_store):
    at = AppTest.from_file(str(REPO / "app" / "pages" / "3_Audit.py"), default_timeout=90)
    at.session_state["principal"] = services.Principal(APP_CURATOR, "curator")
    at = at.run()
    assert not at.exception, [e.value for e in at.exception]
    specs = [json.loads(e.proto.spec) for e in at.get("vega_lite_chart")]
    rated = app_store.df("SELECT DISTINCT o.class FROM ratings r JOIN objects o USING "
                         "(object_id)")["class"]
    assert len(specs) == len(rated) >= 2
    for spec in specs:
        assert spec["columns"] == 3 and spec["facet"]["field"] == "question"
        assert spec["spec"]["width"] == 180          # 3 x 180 px and the axes: inside 1280 px
        assert spec["spec"]["encoding"]["x"]["scale"]["domain"] == [1, 2, 3, 4, 5]
