"""Images and meshes for display: turntable GIFs and a decimated, turnable 3D view."""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from dataset.core.store import Store


def turntable(store: Store, object_id: str) -> np.ndarray | None:
    """The shaded turntable (K, H, W) uint8 of the object's current mesh, or None."""
    with store.read() as con:
        row = con.execute("SELECT r.blob FROM renders r JOIN objects o USING (object_id) "
                          "WHERE r.object_id = ? AND r.kind = 'shaded' "
                          "AND r.mesh_checksum = o.mesh_checksum", [object_id]).fetchall()
    if not row:
        return None
    return _turntable_blob(store, row[0][0])


def _turntable_blob(store: Store, digest: str) -> np.ndarray:
    from dataset.core.codec import load_npz
    return load_npz(store.get_blob(digest, verify=True))["images"]


@lru_cache(maxsize=64)
def turntable_gif(store: Store, digest: str, width: int | None = None) -> bytes:
    """The GIF of the turntable stored as blob `digest`, encoded once per process and width.

    The Annotate page draws one per object for every annotator; encoding twelve frames took
    about a tenth of the page's server time. A blob's name is its content's hash, so the
    cached GIF can never be stale."""
    return gif_bytes(_turntable_blob(store, digest), width=width)


def gif_bytes(images: np.ndarray, ms_per_frame: int = 180, width: int | None = None) -> bytes:
    """An endlessly looping GIF of the turntable: the 360° view without any plugin."""
    import io

    from PIL import Image
    frames = [Image.fromarray(np.asarray(im, dtype=np.uint8)) for im in images]
    if width:
        frames = [f.resize((width, round(f.height * width / f.width))) for f in frames]
    buf = io.BytesIO()
    frames[0].save(buf, format="GIF", save_all=True, append_images=frames[1:], loop=0,
                   duration=ms_per_frame)
    return buf.getvalue()


MAX_VIEW_FACES = 5000


@lru_cache(maxsize=64)
def _decimated(store: Store, checksum: str, max_faces: int) -> tuple[np.ndarray, np.ndarray]:
    with store.read() as con:
        row = con.execute("SELECT blob FROM meshes WHERE checksum = ?", [checksum]).fetchall()
    if not row:
        raise KeyError(f"mesh {checksum} is not in the store")
    return decimated_blob(store, row[0][0], max_faces)


@lru_cache(maxsize=64)
def decimated_blob(store: Store, digest: str,
                   max_faces: int = MAX_VIEW_FACES) -> tuple[np.ndarray, np.ndarray]:
    """The mesh stored as blob `digest`, decimated for the browser (see `decimate`)."""
    from dataset.core.codec import unpack_mesh
    v, f = unpack_mesh(store.get_blob(digest, verify=True))
    return decimate(v, f, max_faces)


def decimate(vertices: np.ndarray, faces: np.ndarray,
             max_faces: int = MAX_VIEW_FACES) -> tuple[np.ndarray, np.ndarray]:
    """At most `max_faces` triangles for the browser, by Open3D's vertex clustering.

    Clustering rather than edge collapse because ShapeNet meshes are triangle soups: clustering
    merges nearby vertices whether or not the pieces are connected. The cell size grows until
    the face budget is met.
    """
    v, f = np.asarray(vertices, float), np.asarray(faces, np.int64)
    if len(f) <= max_faces:
        return v, f
    import open3d as o3d
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f))
    extent = float(np.ptp(v, axis=0).max()) or 1.0
    cell = extent / 64
    while True:
        out = mesh.simplify_vertex_clustering(voxel_size=cell)
        if len(out.triangles) <= max_faces:
            return np.asarray(out.vertices), np.asarray(out.triangles, np.int64)
        cell *= 1.4


def view_mesh(store: Store, object_id: str,
              max_faces: int = MAX_VIEW_FACES) -> tuple[np.ndarray, np.ndarray] | None:
    """The object's stored mesh decimated for an interactive view, or None without a mesh."""
    with store.read() as con:
        row = con.execute("SELECT mesh_checksum FROM objects WHERE object_id = ?",
                          [object_id]).fetchall()
    if not row or row[0][0] is None:
        return None
    return _decimated(store, row[0][0], max_faces)


FIT_DIAGONAL = 1.7   # the aspect box's diagonal that fills the view at the camera below (tried in Chromium)


def fit_aspect(vertices: np.ndarray) -> dict[str, float]:
    """The scene's aspect ratio: the object's true proportions, scaled to fill the view.

    Plotly's ``aspectmode="data"`` scales the box by the cube root of the ranges' product, so a
    long object (a limousine, an airliner) gets a side well over its share and runs out of the
    view at a fixed camera distance. Scaling the box to a fixed diagonal keeps any proportions
    inside the view of the fixed camera, as large as it allows.
    """
    v = np.asarray(vertices, dtype=np.float64)
    span = v.max(axis=0) - v.min(axis=0) if len(v) else np.zeros(3)
    if not np.isfinite(span).all() or span.max() <= 0:
        span = np.ones(3)
    span = np.maximum(span / span.max(), 0.02)     # a flat object keeps a visible thickness
    span = span * FIT_DIAGONAL / np.linalg.norm(span)
    return {"x": float(span[0]), "y": float(span[1]), "z": float(span[2])}


def mesh_figure(vertices: np.ndarray, faces: np.ndarray, height: int = 360):
    """A plotly Mesh3d the person can turn with the mouse (canonical frame: +Z up, front +X)."""
    import plotly.graph_objects as go
    x, y, z = vertices.T
    i, j, k = faces.T
    fig = go.Figure(go.Mesh3d(x=x, y=y, z=z, i=i, j=j, k=k, color="#9aa7b8", flatshading=True,
                              lighting={"ambient": 0.45, "diffuse": 0.8, "specular": 0.1},
                              lightposition={"x": 2, "y": 1, "z": 3}, hoverinfo="skip"))
    fig.update_layout(height=height, margin=dict(l=0, r=0, t=0, b=0),
                      scene=dict(aspectmode="manual", aspectratio=fit_aspect(vertices),
                                 xaxis_visible=False, yaxis_visible=False,
                                 zaxis_visible=False,
                                 camera=dict(eye=dict(x=1.9, y=1.1, z=0.8), up=dict(x=0, y=0, z=1))))
    return fig
