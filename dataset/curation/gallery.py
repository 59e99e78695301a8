"""A labelled PNG grid of shaded renders, so a person can judge the shape families at a glance."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from dataset.geometry.render import render_shaded
from dataset.core.codec import unpack_mesh
from dataset.core.schema import get_class
from dataset.core.store import Store


def _short(name: str) -> str:
    return name.replace("_", "/")[:18]


def _three_quarter(vertices: np.ndarray, faces: np.ndarray, size: int) -> Image.Image:
    """Front-left three-quarter view (azimuth 45°), cropped to the object."""
    img = render_shaded(vertices, faces, k=8, size=2 * size, elevation_deg=25.0)[1]
    ys, xs = np.nonzero(img < 255)
    if len(xs):
        half = max(np.ptp(xs), np.ptp(ys)) // 2 + 6
        cx, cy = (xs.min() + xs.max()) // 2, (ys.min() + ys.max()) // 2
        img = np.pad(img, half, constant_values=255)[cy:cy + 2 * half, cx:cx + 2 * half]
    return Image.fromarray(img).convert("RGB").resize((size, size), Image.LANCZOS)


def gallery(store: Store, class_name: str, n: int = 24, out: str | Path | None = None,
            size: int = 192, columns: int = 6) -> Path:
    """Grid of one three-quarter view per object, captioned with its 1–5 attribute scores."""
    oc = get_class(class_name)
    rows = store.df("""
        SELECT o.object_id, CAST(o.true_scores AS VARCHAR) AS scores, m.blob
        FROM objects o JOIN meshes m ON m.checksum = o.mesh_checksum
        WHERE o.class = ? AND o.status <> 'rejected' ORDER BY o.object_id LIMIT ?""",
                    [class_name, n])
    if rows.empty:
        raise ValueError(f"no meshes of class {class_name!r} in {store.root}; run `python -m "
                         f"dataset build-demo` or `python -m dataset import-meshes` first")
    font = ImageFont.load_default()
    tiles = []
    for oid, scores, blob in rows.itertuples(index=False):
        v, f = unpack_mesh(store.get_blob(blob))
        img = _three_quarter(v, f, size)
        caption = [oid[-18:]]
        if scores:
            s = json.loads(scores)
            caption += [f"{_short(a.name)} {s[a.name]:.1f}" for a in oc.attributes if a.name in s]
        tile = Image.new("RGB", (size, size + 12 * len(caption) + 4), "white")
        tile.paste(img, (0, 0))
        draw = ImageDraw.Draw(tile)
        for i, line in enumerate(caption):
            draw.text((4, size + 2 + 12 * i), line, fill=(0, 0, 0), font=font)
        tiles.append(tile)
    w, h = tiles[0].size
    cols = min(columns, len(tiles))
    grid = Image.new("RGB", (cols * w, -(-len(tiles) // cols) * h), "white")
    for i, tile in enumerate(tiles):
        grid.paste(tile, ((i % cols) * w, (i // cols) * h))
    out = Path(out) if out else store.root / "gallery" / f"{class_name}.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    grid.save(out)
    return out
