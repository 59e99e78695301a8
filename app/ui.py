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
from app.services import common, media, sessions, signin
from dataset.core.credentials import SecretsError
from dataset.core.store import STORE_ENV, default_store_path

PRINCIPAL = "principal"
SESSION = "app_session"  # the sessions.Session behind the principal (absent in AppTest's pages)
REFUSED = "session_refused"
DEVICE = "curator_device_token"  # set after a curator's correct password; the sidebar stores it
# (label, page file relative to Home.py, curators only)
PAGES = [("Home", "Home.py", False), ("Annotate", "pages/1_Annotate.py", False),
         ("Curate", "pages/2_Curate.py", True), ("Audit", "pages/3_Audit.py", True),
         ("Human baseline", "pages/4_Human_baseline.py", False),
         ("Results", "pages/5_Results.py", False), ("Ground", "pages/6_Ground.py", False)]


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
    """The signed-in person: this tab's, else the one a valid session token in the URL or the
    cookie names (a reload, or a page opened by its address)."""
    p = st.session_state.get(PRINCIPAL)
    if p is None and REFUSED not in st.session_state:
        token = st.query_params.get(sessions.QUERY_PARAM) or st.context.cookies.get(sessions.COOKIE)
        if token:
            try:
                s = sessions.resume_session(store(), token)
            except SecretsError as exc:
                secrets_broken(exc)
            except sessions.SessionRefused as exc:
                st.session_state[REFUSED] = str(exc)
                st.query_params.pop(sessions.QUERY_PARAM, None)
            else:
                st.session_state[PRINCIPAL], st.session_state[SESSION] = s.principal, s
                p = s.principal
    return p


def session() -> sessions.Session | None:
    return st.session_state.get(SESSION)


def secrets_broken(exc: SecretsError) -> None:
    """The one message a page shows when STORE/secrets/ is broken (the file from the store and
    the fix, never the server's paths or a traceback); nothing else of the page runs."""
    st.error(f"Refused: {exc.public}")
    st.stop()


def sign_in(p: signin.Principal) -> None:
    """Start a session for someone who just signed in and put its token in the URL; a curator's
    browser also gets a device token (the sign-in throttle then spares it, see `signin`)."""
    try:
        s = sessions.start_session(store(), p)
        if p.is_curator:
            st.session_state[DEVICE] = signin.device_token(store(), p.annotator_id)
    except SecretsError as exc:
        secrets_broken(exc)
    for k in (REFUSED,):
        st.session_state.pop(k, None)
    st.session_state[PRINCIPAL], st.session_state[SESSION] = p, s
    st.query_params[sessions.QUERY_PARAM] = s.token


def client_id() -> signin.Source:
    """Where this sign-in comes from, for the throttle: the tab's Streamlit session id, the
    client's address (the same in every tab; Streamlit gives None for 127.0.0.1 and ::1, which
    the throttle counts as one shared source) and the curator device cookie, if any."""
    from streamlit.runtime.scriptrunner import get_script_run_ctx
    ctx = get_script_run_ctx()
    try:
        address = st.context.ip_address
    except Exception:  # noqa: BLE001 - not served over a websocket (AppTest, bare mode)
        address = None
    device = st.context.cookies.get(signin.DEVICE_COOKIE)
    return signin.Source(session=f"session:{ctx.session_id}" if ctx is not None else None,
                         address=address if isinstance(address, str) else None,
                         device=device if isinstance(device, str) else None)


def _cookie_script(token: str | None, name: str = sessions.COOKIE,
                   max_age: int = sessions.SESSION_HOURS * 3600) -> None:
    """Set (or, with None, expire) the session cookie from the page: Streamlit cannot set one
    from the server, and the cookie is what lets a page opened by its bare address resume."""
    import json

    value = json.dumps(f"{name}={token}; path=/; SameSite=Strict; max-age={max_age}" if token
                       else f"{name}=; path=/; SameSite=Strict; max-age=0")
    st.iframe(f"<script>window.parent.document.cookie = {value};</script>", height=1)


def _nav(p: signin.Principal | None, s: sessions.Session | None) -> None:
    """Links to the pages this person may use (Streamlit's own list, which shows every page to
    everyone, is switched off in .streamlit/config.toml); the token rides along in each."""
    from streamlit.errors import StreamlitAPIException
    params = {sessions.QUERY_PARAM: s.token} if s is not None else None
    for label, path, curators_only in PAGES:
        if (p is None and label != "Home") or (curators_only and not p.is_curator):
            continue
        try:
            st.page_link(path, label=label, query_params=params)
        except StreamlitAPIException:  # AppTest runs a page file as its own entry point
            return


def sidebar() -> None:
    p = principal()
    s = session()
    if s is not None and st.query_params.get(sessions.QUERY_PARAM) != s.token:
        st.query_params[sessions.QUERY_PARAM] = s.token  # a page switch dropped it: F5 keeps it
    with st.sidebar:
        _nav(p, s)
        if p is None:
            st.caption("Not signed in — sign in on the Home page.")
            if REFUSED in st.session_state:
                st.caption(st.session_state[REFUSED])
                if st.context.cookies.get(sessions.COOKIE):
                    _cookie_script(None)
        else:
            st.caption(f"Signed in as **{p.annotator_id}** ({p.role})")
            if s is not None and st.context.cookies.get(sessions.COOKIE) != s.token:
                _cookie_script(s.token)
            device = st.session_state.get(DEVICE)
            if device and st.context.cookies.get(signin.DEVICE_COOKIE) != device:
                _cookie_script(device, signin.DEVICE_COOKIE, signin.DEVICE_DAYS * 86400)
            if st.button("Sign out", key="sign_out"):
                if s is not None:
                    try:
                        sessions.end_session(store(), s.token)
                    except SecretsError as exc:
                        secrets_broken(exc)
                for k in list(st.session_state.keys()):
                    del st.session_state[k]
                st.session_state[REFUSED] = "signed out"
                st.query_params.clear()
                st.rerun()


def require_signed_in() -> signin.Principal:
    p = principal()
    if p is None:
        st.warning("Sign in on the Home page first (annotators with a worker id, curators with "
                   "their password).")
        st.stop()
    try:
        signin.check_not_banned(store(), p)
    except PermissionError as exc:
        st.error(f"Refused: {exc}.")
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


def page(title: str, heading: str | None = None, curator: bool = False
         ) -> tuple[signin.Principal, AppStore]:
    """A page's first lines, the same on every page: its config, the sidebar, the role check (on
    the server, every run) and the store."""
    st.set_page_config(page_title=title, layout="wide")
    sidebar()
    principal_ = require_curator() if curator else require_signed_in()
    store_ = store()
    st.title(heading or title)
    return principal_, store_


def plain(text: str) -> str:
    """Stored text shown as Markdown, every Markdown character escaped: a description is
    someone's input and must not become a link, an image fetched from elsewhere, a heading or
    a coloured directive."""
    return _MARKDOWN_SPECIAL.sub(r"\\\1", " ".join(str(text).split()))


NO_TURNTABLE = "no turntable rendered for this object (run `python -m dataset render`)"


def turntable(images, caption: str | None = None, width: int = 260) -> None:
    """The shaded turntable as a looping GIF: the 360° view, turning by itself."""
    if images is None:
        st.info(NO_TURNTABLE)
        return
    st.image(media.gif_bytes(images, width=width), caption=caption)


def pole_examples(store_, cls) -> None:
    """For each question, the object annotators rated lowest and highest on it (one view each),
    captioned with the scale's two end labels."""
    from app.services import annotation
    ends = annotation.pole_examples(store_, cls.name)
    for attr in cls.attributes:
        low, high = ends[attr.name]
        if low is None:
            continue
        st.caption(f"**{attr.question}**")
        for col, oid, label in zip(st.columns(2), (low, high), (attr.labels[0], attr.labels[-1])):
            images = media.turntable(store_, oid)
            if images is not None:
                col.image(images[0], caption=f"{label} ({oid})", width=150)


def turntable_blob(store_, digest: str | None, width: int = 260) -> None:
    """`turntable` for the render stored as blob `digest` (None: none rendered), its GIF
    encoded once per process (`media.turntable_gif`)."""
    if digest is None:
        st.info(NO_TURNTABLE)
        return
    st.image(media.turntable_gif(store_, digest, width))


def mesh(store_, object_id: str, key: str, height: int = 360, blob: str | None = None) -> None:
    """The object's mesh as a plotly 3D view; `blob` (the mesh's blob, when the caller knows
    it) spares a read of store.duckdb."""
    got = media.decimated_blob(store_, blob) if blob else media.view_mesh(store_, object_id)
    if got is None:
        st.info("no mesh stored for this object")
        return
    v, f = got
    st.plotly_chart(media.mesh_figure(v, f, height=height), key=key,
                    config={"displaylogo": False})
    st.caption(f"interactive: drag to turn, scroll to zoom ({len(f)} triangles shown)")


# The Annotate page at 1280 px (a laptop, the sidebar open): the widest scale, a car's
# "Emergency ... Maybe Non-emergency ... Non-emergency", wrapped onto two lines in Streamlit's
# defaults (14 px labels 16 px apart in a 415 px column), so the scale no longer read as one
# row of five. Narrower page margins, a wider questions column (the page's [1, 2]), 13 px
# labels 8 px apart: the widest takes about 575 px of the column's 595.
_ANNOTATE_CSS = """<style>
[data-testid="stMainBlockContainer"] { padding-left: 2rem; padding-right: 2rem; }
[class*="st-key-annotate-form-"] [role="radiogroup"] { gap: 0.25rem 0.5rem; }
[class*="st-key-annotate-form-"] [role="radiogroup"] label p { font-size: 0.8125rem !important; }
</style>"""


def annotate_layout() -> None:
    """The Annotate page's spacing (see `_ANNOTATE_CSS`): a scale's five answers on one line."""
    st.html(_ANNOTATE_CSS)


DEFAULT_TARGET = 20


def session_target() -> int:
    """Responses to aim for in this session: `?target=N` (a crowd task's link sets it), else 20."""
    raw = st.query_params.get("target", "")
    return int(raw) if raw.isdigit() and 1 <= int(raw) <= 1000 else DEFAULT_TARGET


# Installed once into the page itself (not the component's iframe, which is replaced with every
# object): keys act only on the Annotate form (the container keyed "annotate-form-<token>").
_HOTKEYS_JS = r"""
(function () {
  if (window.__gbeoHotkeys) return;
  window.__gbeoHotkeys = true;
  const form = (token) => document.querySelector(token ? '.st-key-annotate-form-' + token
                                                      : '[class*="st-key-annotate-form-"]');
  const groups = (f) => Array.from(f.querySelectorAll('[role="radiogroup"]'));
  function focusAt(f, j) {
    const gs = groups(f);
    if (j >= gs.length) {
      const t = f.querySelector('textarea');
      if (t) t.focus();
      return;
    }
    j = Math.max(0, j);
    const g = gs[j];
    if (!g) return;
    const inp = g.querySelector('input[type="radio"]:checked') || g.querySelector('input[type="radio"]');
    if (inp) { inp.focus({preventScroll: true}); g.scrollIntoView({block: 'nearest'}); }
  }
  // The description as typed, kept in this tab until the server has it: Streamlit sends a text
  // area's value only when it loses focus, so F5 in mid-sentence would otherwise lose it.
  const KEPT = 'gbeo-description-';
  function restore(f, token) {
    const t = f.querySelector('textarea');
    const kept = sessionStorage.getItem(KEPT + token);
    if (!t || kept === null || kept === t.value) return;  // this tab typed after the last save
    const set = Object.getOwnPropertyDescriptor(HTMLTextAreaElement.prototype, 'value').set;
    t.focus();
    set.call(t, kept);
    t.dispatchEvent(new Event('input', {bubbles: true}));
    t.blur();  // Streamlit takes the value now, and saves the draft
  }
  document.addEventListener('input', (e) => {
    const f = form(window.__gbeoToken);
    if (f && e.target.tagName === 'TEXTAREA' && f.contains(e.target)) {
      try { sessionStorage.setItem(KEPT + window.__gbeoToken, e.target.value); } catch (err) { }
    }
  }, true);
  window.__gbeoNewObject = function (token) {
    if (window.__gbeoToken && window.__gbeoToken !== token) sessionStorage.removeItem(KEPT + window.__gbeoToken);
    window.__gbeoToken = token;
    document.querySelectorAll('[data-testid="stMain"], [data-testid="stAppViewContainer"], section.main')
      .forEach((el) => { el.scrollTop = 0; });
    window.scrollTo(0, 0);
    let tries = 0;
    const wait = setInterval(() => {
      const f = form(token);
      if ((f && groups(f).length) || ++tries > 50) {
        clearInterval(wait);
        if (f) { restore(f, token); focusAt(f, 0); }
      }
    }, 100);
  };
  document.addEventListener('keydown', (e) => {
    const f = form();
    if (!f || e.altKey || e.metaKey || e.isComposing) return;
    const t = e.target, tag = t && t.tagName;
    if (!(t === document.body || f.contains(t))) return;  // the sidebar, a popover: untouched
    const typing = tag === 'TEXTAREA' || (tag === 'INPUT' && t.type !== 'radio');
    if (e.key === 'Enter' && !e.shiftKey) {
      if (tag === 'BUTTON' || (typing && tag !== 'TEXTAREA')) return;
      e.preventDefault(); e.stopPropagation();
      if (typing) t.blur();  // Streamlit takes a text area's value when it loses focus
      setTimeout(() => {
        const b = Array.from(f.querySelectorAll('button')).find((x) => x.innerText.trim() === 'Submit');
        if (b) b.click();
      }, typing ? 200 : 0);
      return;
    }
    if (typing || e.ctrlKey) return;
    const gs = groups(f);
    const i = gs.findIndex((g) => g.contains(t));
    if (e.key >= '1' && e.key <= '5') {
      const g = gs[i < 0 ? 0 : i];
      const inp = g && g.querySelectorAll('input[type="radio"]')[Number(e.key) - 1];
      if (!inp) return;
      e.preventDefault(); e.stopPropagation();  // not the radio group's own key handling
      inp.click();
      focusAt(f, (i < 0 ? 0 : i) + 1);
    } else if (e.key === 'ArrowDown' || e.key === 'ArrowUp') {
      if (i < 0 && t !== document.body) return;
      e.preventDefault(); e.stopPropagation();
      focusAt(f, i + (e.key === 'ArrowDown' ? 1 : -1));
    }
  }, true);
  const style = document.createElement('style');
  style.textContent = '[class*="st-key-annotate-form-"] [data-testid="stRadio"]:focus-within {' +
    'outline: 2px solid #ff4b4b; outline-offset: 4px; border-radius: 4px; }';
  document.head.appendChild(style);
})();
"""


def hotkeys(token: str) -> None:
    """The Annotate page's keys, and a scroll to the top with the first question focused for
    each new object (the component is keyed by the form's token, so it runs once per object)."""
    import json
    st.iframe(
        "<script>const d = window.parent.document;"
        "if (!window.parent.__gbeoHotkeys) { const s = d.createElement('script');"
        f"s.textContent = {json.dumps(_HOTKEYS_JS)}; d.head.appendChild(s); }}"
        f"window.parent.__gbeoNewObject({json.dumps(token)});</script>", height=1)
