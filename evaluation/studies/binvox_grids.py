"""Study `binvox-grids` (issue 39.1): does a binvox-only model reach the store as its mesh would?

For every ShapeNet v2 model under ``<shared>/real/shapenet`` that has both a mesh and ShapeNet's
``solid.binvox``, it makes the 64^3 grid both ways and compares them (``grid_agreement``):

* ``mesh``: the mesh normalized on its bounding box and voxelized (``voxelize``), the reference;
* ``before``: the binvox path before issue 39: its surface normalized on the occupied voxels'
  box, then every overlapping binvox voxel max-pooled (``binvox_to_canonical``);
* ``after``: the binvox path now: placed on the model's bounds (``binvox_bounds`` with the
  json's proportions) and sampled on the voxelizer's 2x lattice (``binvox_to_grid``);
* ``ceiling``: the voxelizer run on binvox's own lattice against binvox pooled 2x2x2, i.e. how
  far two voxelizations of one mesh agree with no resampling at all (the bound a resampler
  cannot beat).

Run: ``python -m evaluation.studies.binvox_grids [--shared ../shared]`` (a second per model).
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

RESOLUTION = 64
MAX_FILE_BYTES = 64 << 20


@dataclass(frozen=True)
class GridRow:
    """One model and one way of making its binvox grid, against its mesh's grid."""
    model: str
    path: str
    agreement: dict


def paired_models(shared: Path) -> list[Path]:
    """The ``models`` folders under ``shared/real/shapenet`` with a mesh and a solid binvox."""
    base = shared / "real" / "shapenet"
    return sorted(d for d in base.glob("*/*/models")
                  if (d / "model_normalized.obj").is_file()
                  and (d / "model_normalized.solid.binvox").is_file())


def compare_model(folder: Path, root: Path, resolution: int = RESOLUTION) -> list[GridRow]:
    """The four grids of one mesh+binvox model, compared with the mesh path's."""
    from dataset.core.safefile import read_checked
    from dataset.geometry.binvox import (binvox_bounds, binvox_in_frame, binvox_to_canonical,
                                         binvox_to_grid, box_transform, grid_agreement,
                                         model_extents,
                                         read_binvox)
    from dataset.geometry.frames import SOURCE_ROTATIONS
    from dataset.geometry.normalize import normalize
    from dataset.geometry.voxelize import voxelize
    from dataset.sources.mesh_io import load_mesh
    rot = SOURCE_ROTATIONS["shapenet"]
    mesh = load_mesh(folder / "model_normalized.obj", root, max_bytes=MAX_FILE_BYTES)
    normalized, transform = normalize(np.asarray(mesh.vertices, np.float64) @ rot.T)
    reference = voxelize(normalized, mesh.faces, resolution)
    bv = read_binvox(folder / "model_normalized.solid.binvox", root, MAX_FILE_BYTES)

    def placed(bounds: np.ndarray) -> np.ndarray:
        return box_transform(bounds, rot)

    extents = model_extents(read_checked(folder / "model_normalized.json", root, 1 << 20),
                            folder / "model_normalized.json")
    before = binvox_to_canonical(bv, placed(binvox_bounds(bv)), "shapenet", resolution)
    after = binvox_to_grid(bv, placed(binvox_bounds(bv, extents)), "shapenet", resolution)
    pooled, lower, size = binvox_in_frame(bv, transform)
    own = voxelize(normalized, mesh.faces, resolution, 2, lower, size)
    name = folder.parent.name[:8]
    return [GridRow(name, "before", grid_agreement(reference, before)),
            GridRow(name, "after", grid_agreement(reference, after)),
            GridRow(name, "ceiling", grid_agreement(own, pooled))]


def table(rows: list[GridRow]) -> str:
    """The comparison as a markdown table (extents: mesh -> binvox, only where they differ)."""
    out = ["| model | binvox path | IoU | volume ratio | extents (mesh → binvox) | "
           "centroid offset (voxels) | shell (voxels) |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        a = r.agreement
        ext = "; ".join(f"{'xyz'[i]} {m[0]}-{m[1]} → {o[0]}-{o[1]}" for i, (m, o) in
                        enumerate(zip(a["extents_reference"], a["extents_other"])) if m != o)
        off = ", ".join(f"{x:+.2f}" for x in a["centroid_offset"])
        out.append(f"| {r.model} | {r.path} | {a['iou']:.3f} | {a['volume_ratio']:.3f} | "
                   f"{ext or 'same'} | {off} | {a['shell_voxels']:+.2f} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m evaluation.studies.binvox_grids",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--shared", type=Path, default=Path("../shared"))
    args = parser.parse_args(argv)
    root = args.shared.resolve()
    folders = paired_models(root)
    if not folders:
        print(f"{root}/real/shapenet: no model with both model_normalized.obj and "
              f"model_normalized.solid.binvox", file=sys.stderr)
        return 2
    rows = [row for folder in folders for row in compare_model(folder, root)]
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
