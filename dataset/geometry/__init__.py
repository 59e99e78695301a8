"""Pure geometry for the mesh pipeline: canonical frames, normalisation,
voxel occupancy, binvox import and depth/shaded rendering. No I/O beyond files
the caller names, no database."""

from .binvox import Binvox, binvox_in_frame, binvox_to_canonical, read_binvox
from .frames import SOURCE_ROTATIONS, axes_matrix, to_canonical
from .normalize import apply_transform, normalize
from .render import (
    Camera,
    build_scene,
    cast_depth,
    load_npz,
    npz_bytes,
    render_depth,
    render_shaded,
    sample_views,
    turntable,
    view_label,
)
from .voxelize import fill_enclosed, iou, pack, surface_voxels, unpack, voxelize

__all__ = [
    "Binvox",
    "Camera",
    "build_scene",
    "cast_depth",
    "SOURCE_ROTATIONS",
    "apply_transform",
    "axes_matrix",
    "binvox_in_frame",
    "binvox_to_canonical",
    "fill_enclosed",
    "iou",
    "load_npz",
    "npz_bytes",
    "normalize",
    "pack",
    "read_binvox",
    "render_depth",
    "render_shaded",
    "sample_views",
    "surface_voxels",
    "to_canonical",
    "turntable",
    "unpack",
    "view_label",
    "voxelize",
]
