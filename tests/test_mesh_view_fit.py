"""The app's 3D view keeps the whole object in view, whatever its proportions (issue 29.1).

Regression: with plotly's ``aspectmode="data"`` a 4 : 0.9 : 0.7 box (a limousine's
proportions) ran out of the left and bottom edges of the view.
"""
from __future__ import annotations

import numpy as np
import pytest

from app.services.media import FIT_DIAGONAL, fit_aspect, mesh_figure

BOXES = {"long": (4.0, 0.9, 0.7), "cube": (1.0, 1.0, 1.0), "tall": (0.5, 0.5, 2.0),
         "flat": (2.0, 2.0, 0.0)}


def _box(extents):
    import trimesh
    box = trimesh.creation.box(extents=[max(e, 1e-9) for e in extents])
    return np.asarray(box.vertices), np.asarray(box.faces)


def test_aspect_keeps_proportions_at_a_fixed_diagonal():
    a = fit_aspect(_box(BOXES["long"])[0])
    r = np.array([a["x"], a["y"], a["z"]])
    assert np.linalg.norm(r) == pytest.approx(FIT_DIAGONAL)
    assert r / r[0] == pytest.approx(np.array(BOXES["long"]) / 4.0, rel=1e-6)
    flat = fit_aspect(_box(BOXES["flat"])[0])
    assert flat["z"] > 0                                   # still visible
    assert fit_aspect(np.zeros((0, 3)))["x"] == pytest.approx(FIT_DIAGONAL / np.sqrt(3))
    assert fit_aspect(np.array([[0, 0, 0], [np.nan, 1, 1]]))["x"] > 0


def test_the_whole_object_is_drawn_inside_the_view_in_chromium(tmp_path):
    from test_app_browser import ARGS, CHROMIUM
    if not CHROMIUM.exists():
        pytest.skip("Debian chromium is not installed at /usr/bin/chromium")
    from PIL import Image
    from playwright.sync_api import sync_playwright
    height = 360
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=ARGS, headless=True)
        try:
            for name in ("long", "cube", "tall"):
                fig = mesh_figure(*_box(BOXES[name]), height=height)
                html = tmp_path / f"{name}.html"
                html.write_text(fig.to_html(include_plotlyjs=True, full_html=True,
                                            config={"displayModeBar": False}))
                page = browser.new_page(viewport={"width": 600, "height": height})
                page.goto(html.as_uri())
                page.wait_for_selector(".gl-container canvas", timeout=30_000)
                page.wait_for_timeout(1500)
                png = tmp_path / f"{name}.png"
                page.screenshot(path=str(png))
                img = np.asarray(Image.open(png).convert("L"))
                ink = np.argwhere(img < 235)                 # the shaded mesh, not the background
                assert len(ink) > 2000, f"{name}: nothing drawn"
                (top, left), (bottom, right) = ink.min(axis=0), ink.max(axis=0)
                h, w = img.shape
                assert top > 2 and left > 2 and bottom < h - 3 and right < w - 3, \
                    f"{name} touches the edge of the view: rows {top}..{bottom} of {h}, " \
                    f"columns {left}..{right} of {w}"
                assert (bottom - top) > 0.3 * h or (right - left) > 0.3 * w, f"{name} is tiny"
        finally:
            browser.close()
