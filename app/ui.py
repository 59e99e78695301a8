"""Streamlit pieces every page shares: the store handle, the signed-in person, the guards.

The guards run on the server as the first thing a page does, so typing a curator page's
address as an annotator gets the refusal, not the page (hiding a link would not be enough).
"""
from __future__ import annotations

import os
import re
import sys

import streamlit as st

from app.appstore import AppStore
from app.services import common, media, signin
from dataset.core.store import STORE_ENV, default_store_path

PRINCIPAL = "principal"


def store_path() -> str:
    """`streamlit run app/Home.py -- --store PATH`, else $GBEO_STORE, else ./store."""
    argv = sys.argv[1:]
    for i, a in enumerate(argv):
        if a == "--store" and i + 1 < len(argv):
            return argv[i + 1]
        if a.startswith("--store="):
            return a.split("=", 1)[1]
    return os.environ.get(STORE_ENV) or str(default_store_path())


@st.cache_resource(show_spinner=False)
def _store(path: str) -> AppStore:
    return common.open_store(path)


def store() -> AppStore:
    return _store(os.path.abspath(store_path()))


def principal() -> signin.Principal | None:
    return st.session_state.get(PRINCIPAL)


def sidebar() -> None:
    p = principal()
    with st.sidebar:
        if p is None:
            st.caption("Not signed in — sign in on the Home page.")
        else:
            st.caption(f"Signed in as **{p.annotator_id}** ({p.role})")
            if st.button("Sign out", key="sign_out"):
                for k in list(st.session_state.keys()):
                    del st.session_state[k]
                st.rerun()


def require_signed_in() -> signin.Principal:
    p = principal()
    if p is None:
        st.warning("Sign in on the Home page first (annotators with a worker id, curators with "
                   "their password).")
        st.stop()
    return p


def require_curator() -> signin.Principal:
    """The curator principal, or an error and nothing else of the page."""
    p = principal()
    try:
        signin.check_curator(store(), p)
    except PermissionError as exc:
        st.error(f"Refused: {exc}.")
        st.stop()
    return p


# CommonMark's escapable punctuation that matters, plus ':' and '@' (GFM autolinks, Streamlit's
# :colour[...] and :material/icon: directives).
_MARKDOWN_SPECIAL = re.compile(r"([\\`*_{}\[\]()#+\-.!|<>~$:@&])")


def plain(text: str) -> str:
    """Stored text shown as Markdown, every Markdown character escaped: a description is
    someone's input and must not become a link, an image fetched from elsewhere, a heading or
    a coloured directive."""
    return _MARKDOWN_SPECIAL.sub(r"\\\1", " ".join(str(text).split()))


def turntable(images, caption: str | None = None, width: int = 260) -> None:
    """The shaded turntable as a looping GIF: the 360° view, turning by itself."""
    if images is None:
        st.info("no turntable rendered for this object (run `python -m dataset render`)")
        return
    st.image(media.gif_bytes(images, width=width), caption=caption)


def mesh(store_, object_id: str, key: str, height: int = 360) -> None:
    got = media.view_mesh(store_, object_id)
    if got is None:
        st.info("no mesh stored for this object")
        return
    v, f = got
    st.plotly_chart(media.mesh_figure(v, f, height=height), key=key,
                    config={"displaylogo": False})
    st.caption(f"interactive: drag to turn, scroll to zoom ({len(f)} triangles shown)")
