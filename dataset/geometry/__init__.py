"""Pure geometry for the mesh pipeline: canonical frames (`frames`), normalisation
(`normalize`), solid voxel occupancy (`voxelize`), binvox import (`binvox`) and depth/shaded
rendering (`render`). No I/O beyond files the caller names, no database.

Import the submodule you need: `render` and `voxelize` load Open3D, which costs about a second
and 200 MB, so this package does not import them for you.
"""
